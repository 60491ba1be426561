"""The learner: discrete soft actor-critic on embeddings, its replay and demonstration
buffers, the batches that mix them, and the network blocks it shares with the reward model."""
