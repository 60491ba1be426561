"""MiniGrid and BabyAI: the BFS expert (the family itself is in ``dip_core.envs.families``)."""
