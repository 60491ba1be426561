"""Demonstrations on disk: the typed, versioned dataset, recording the scripted expert and
diverse frames, Minari import and export, and a small sample store for trying the labeler."""
