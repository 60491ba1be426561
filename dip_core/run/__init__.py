"""Running: the run config, the methods registry, the training loop, run folders and their
metrics, evaluation and results, sweeps (one after another or on Ray), and the defaults
(paths, devices, metric keys) every command shares."""
