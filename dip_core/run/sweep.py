"""A grid of runs (methods x seeds, or any set of configs), each in a run folder of its own.

``run_one`` trains one config in its folder: a finished run with the same config is reused, an
unfinished one resumes from its last checkpoint. ``run_on_ray`` makes calls like that at once, as
Ray tasks: on a local Ray instance (``num_cpus`` cores), or on the cluster at ``RAY_ADDRESS``
when that is set. A call that fails is reported (its name and the error) while the others go on;
a restarted sweep reuses every run that finished, so it only trains the rest.

Ray is an optional extra (``pip install -e ".[ray]"``): only ``run_on_ray`` imports it, so
importing this module (or ``dip_core``) never does.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dip_core.run.config import TrainConfig, load_config, saved_code
from dip_core.run.provenance import code_record
from dip_core.run.ray_init import connect, import_ray
from dip_core.run.trainer import Trainer


def _same_config(run_dir: Path, cfg: TrainConfig) -> bool:
    try:
        return load_config(run_dir) == cfg
    except (FileNotFoundError, ValueError):
        return False


def _other_code(run_dir: Path) -> str | None:
    """Why the run in ``run_dir`` was made by other code than this process runs (None: same)."""
    have = (saved_code(run_dir) or {}).get("code_digest")
    now = code_record()["code_digest"]
    if have == now:
        return None
    return f"made by other code (digest {have or 'not recorded'}, this code {now})"


def run_one(
    cfg: TrainConfig, run_dir: Path, *, fresh: bool, progress: bool = True
) -> dict[str, Any]:
    """Train ``cfg`` in ``run_dir`` (reusing a finished run, resuming an unfinished one) and
    return its ``summary.json``. ``fresh`` deletes the folder first. A run with the same config
    made by other code (``provenance.code_record``) is trained again from the start: a table
    of this code must not hold an older code's figures."""
    run_dir = Path(run_dir)
    stale = (run_dir / "config.json").is_file() and _other_code(run_dir)
    if stale and not fresh and _same_config(run_dir, cfg):
        print(f"{run_dir}: {stale}; training it again", flush=True)
        fresh = True
    if fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    has_run = (run_dir / "config.json").is_file()
    if has_run and not _same_config(run_dir, cfg):
        raise SystemExit(
            f"{run_dir}: holds a run with another config; pass --fresh to replace it or choose"
            " another --out"
        )
    summary = run_dir / "summary.json"
    if has_run and summary.is_file():
        print(f"reusing the finished run in {run_dir}", flush=True)
    else:
        print(f"training {cfg.method} (seed {cfg.seed}) in {run_dir}", flush=True)
        Trainer(cfg, run_dir, progress=progress).train(resume=has_run)
    return json.loads(summary.read_text())


@dataclass(frozen=True)
class Sweep:
    """What ``run_on_ray`` gathered: each call's result, or its error, by name."""

    results: dict[str, Any]
    errors: dict[str, str]
    """name -> the error (``Type: message``); its traceback went to stderr."""
    seconds: float


def _call(cwd: str, fn: Callable[[], Any]) -> tuple[bool, Any, str]:
    """One Ray task: ``fn()`` in the driver's working directory (relative paths in configs and
    run folders mean the same as in the driver). ``(ok, result or error, traceback)``."""
    try:
        if not Path(cwd).is_dir():
            raise FileNotFoundError(
                f"the driver's working directory {cwd} is not on this node: run folders, demos"
                " and encoders must be at the same path on every node (a shared filesystem)"
            )
        os.chdir(cwd)
        return True, fn(), ""
    except (Exception, SystemExit) as exc:  # run_one reports a clash of configs by SystemExit
        short = "".join(traceback.format_exception_only(exc)).strip()
        return False, short, traceback.format_exc()


def run_on_ray(
    calls: Mapping[str, Callable[[], Any]],
    *,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
) -> Sweep:
    """Each of ``calls`` (name -> a picklable function of no arguments, e.g. a
    ``functools.partial`` of ``run_one``) as a Ray task of ``cpus_per_run`` CPUs. Connects first
    (``connect(num_cpus)``) unless Ray is already initialised, and then shuts Ray down again when
    done. Results come back in the order of ``calls``; a failed call is in ``errors``."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        where = connect(num_cpus)
    else:
        where = "the running Ray instance"
    t0 = time.perf_counter()
    task = ray.remote(num_cpus=cpus_per_run, max_retries=0)(_call)
    cwd = os.getcwd()
    print(f"sweep: {len(calls)} runs on {where}, {cpus_per_run:g} CPU each", flush=True)
    pending = {task.options(name=name).remote(cwd, fn): name for name, fn in calls.items()}
    results: dict[str, Any] = {}
    errors: dict[str, str] = {}
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            name = pending.pop(ref)
            try:
                ok, value, tb = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory)
                ok, value, tb = False, f"{type(exc).__name__}: {exc}".strip(), str(exc)
            done = len(calls) - len(pending)
            elapsed = time.perf_counter() - t0
            if ok:
                results[name] = value
                print(f"sweep: {name} done ({done}/{len(calls)}, {elapsed:.0f} s)", flush=True)
            else:
                errors[name] = value or "failed"
                print(f"sweep: {name} FAILED ({done}/{len(calls)}): {value}", flush=True)
                print(f"sweep: {name}: {tb}", file=sys.stderr, flush=True)
    finally:
        if started:
            ray.shutdown()  # also stops the workers' log stream before the caller prints
    ordered = {name: results[name] for name in calls if name in results}
    return Sweep(ordered, {name: errors[name] for name in calls if name in errors},
                 time.perf_counter() - t0)  # fmt: skip
