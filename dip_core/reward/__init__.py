"""The learned reward: the Bradley-Terry reward model, the reward rounds that infer demo-vs-agent
preferences and retrain it, the labelled pairs it trains on, its diagnostics and shortcut
probes, the rounds' schedule, and the simulated teacher that answers queries as a person would."""
