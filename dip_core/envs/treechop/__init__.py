"""TreeChop on Crafter: the env, its cached worlds, the scripted expert, Crafter imports."""
