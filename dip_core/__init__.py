"""dip-rl: Demonstration-Inferred Preference Reinforcement Learning.

Importing the package registers the Gymnasium environments (``dip_core/TreeChop-v0``,
``dip_core/WoodPickaxe-v0``).
"""

from __future__ import annotations

from dip_core.registration import register_envs

register_envs()

__all__ = ["register_envs"]
__version__ = "0.1.0"
