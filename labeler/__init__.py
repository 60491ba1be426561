"""The Viser web UI for preference labelling."""
