"""Frames to embeddings: the autoencoder pre-trained on demos and diverse frames (frozen as the
encoder), and the step inputs (changed flag, previous action) a run's agent and reward read."""
