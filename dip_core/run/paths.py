"""Where things go by default: one home for the folder names every command and config uses.

Paths are relative to the working directory (a checkout or a project folder). TreeChop keeps the
names it always had; any other env gets folders of its own, named after its id.
"""

from __future__ import annotations

import re

DATASETS = "datasets"
RUNS = "runs"
WORLDS = f"{DATASETS}/worlds"
"""Generated Crafter worlds, shared by every run."""
TREECHOP_DEMOS = f"{DATASETS}/treechop_demos"
TREECHOP_DIVERSE = f"{DATASETS}/diverse_frames"
TREECHOP_ENCODER = f"{RUNS}/autoencoder"
CRAFTER_IMPORT = f"{DATASETS}/crafter_import"


def slug(env_id: str) -> str:
    """A folder name for an env id: ``MiniGrid-DoorKey-6x6-v0`` -> ``minigrid-doorkey-6x6-v0``."""
    return re.sub(r"[^a-z0-9]+", "-", env_id.split(":")[-1].lower()).strip("-")


def env_folders(env_id: str, view: str = "full") -> dict[str, str]:
    """Default ``demos``, ``diverse`` and ``encoder`` folders of an env other than TreeChop (of
    its agent-centred frames apart: ``<env>-agent``)."""
    name = slug(env_id) + ("" if view == "full" else f"-{view}")
    return {
        "demos": f"{DATASETS}/{name}/demos",
        "diverse": f"{DATASETS}/{name}/diverse",
        "encoder": f"{RUNS}/autoencoder-{name}",
    }
