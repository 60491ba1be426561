"""Which torch device a run computes on: ``cpu``, ``cuda`` or ``auto`` (CUDA when present).

Used by the autoencoder's pre-training and the frozen encoder, SAC (acting, updates, BC) and the
evaluation. The reward model's fit stays on the CPU: a few hundred to a few thousand pairs of
small MLP steps, bound by Python overhead rather than arithmetic. Checkpoints are written from
CPU copies of the weights' device and read with ``map_location``, so a run trained on one device
evaluates or resumes on another.
"""

from __future__ import annotations

from typing import Literal

import torch

Device = Literal["cpu", "cuda", "auto"]


def resolve(name: Device | str) -> torch.device:
    """The torch device for a config's ``device`` setting; a clear error where it cannot be."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "field 'device' is 'cuda' but this torch has no CUDA device (torch "
            f"{torch.__version__}, cuda {torch.version.cuda}); use --device cpu or auto"
        )
    if name not in ("cpu", "cuda"):
        raise ValueError(f"field 'device' = {name!r}: expected 'cpu', 'cuda' or 'auto'")
    return torch.device(name)
