"""Ray, an optional extra (``pip install -e ".[ray]"``): importing it with an error that names
the fix, and connecting to a cluster or starting a local instance. Only the modules that use Ray
(``dip_core.run.sweep``'s ``run_on_ray``, the envs of ``vector="ray"``) call these; importing
``dip_core`` never imports Ray."""

from __future__ import annotations

import os

RAY_MISSING = 'Ray is an optional extra, not installed here: pip install -e ".[ray]"'


def import_ray():
    """The ``ray`` module, or an ImportError that names the fix."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"{RAY_MISSING} ({exc})") from exc
    return ray


def connect(num_cpus: int | None = None) -> str:
    """``ray.init``: the cluster at ``RAY_ADDRESS`` when it is set (its own cores), else a local
    instance with ``num_cpus`` cores (default: all of this machine's). Returns which."""
    ray = import_ray()
    address = os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address)
        return f"the Ray cluster at {address}"
    cpus = num_cpus or os.cpu_count() or 1
    ray.init(address="local", num_cpus=cpus, include_dashboard=False)  # never a running one
    return f"a local Ray instance with {cpus} CPU{'s' if cpus != 1 else ''}"
