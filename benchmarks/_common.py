"""Helpers shared by the benchmarks: raw env speed, config overrides, a perf_counter phase profiler
that wraps methods in place, a grid of runs one after another or on Ray, and the last-line JSON."""

from __future__ import annotations

import contextlib
import functools
import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from dip_core.envs.treechop.env import ACTION_NAMES, TreeChopConfig, TreeChopEnv
from dip_core.run.config import TrainConfig

CHROMIUM = "/usr/bin/chromium"
"""Debian's Chromium: the benchmarks that drive the labeler never download a browser."""
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]


def give_name(page, name: str) -> None:
    """Type ``name`` into the labeler's name field and press *Use this name* (nobody answers
    before that; the browser remembers it for the next visit)."""
    row = page.locator(".mantine-Flex-root", has=page.locator("label", has_text="Labeler name"))
    field = row.locator("input").first
    field.wait_for(timeout=60_000)
    field.fill(name)
    page.get_by_role("button", name="Use this name", exact=True).click()


def raw_env_steps_per_s(cfg: TreeChopConfig, steps: int, seed: int = 0) -> float:
    """Env steps/s of one ``TreeChopEnv`` under uniform random actions, resets included."""
    env = TreeChopEnv(cfg)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(len(ACTION_NAMES))))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def with_overrides(cfg: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """``cfg`` with dotted-key overrides (``{"sac.hidden": 128, "num_envs": 8}``), validated."""
    data = cfg.model_dump(mode="json")
    for key, value in overrides.items():
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        if leaf not in node:
            raise KeyError(f"override {key!r}: TrainConfig has no field {leaf!r} there")
        node[leaf] = value
    return TrainConfig.model_validate(data)


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["sac.hidden=128", "update_every=8"]`` -> dict (values parsed as JSON, else strings)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. update_every=8")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


class PhaseProfiler:
    """Exclusive wall time per named phase, collected by wrapping methods in place.

    Nested phases are subtracted from their parent (e.g. reward training inside a reward round),
    so the phases add up to at most the wall time. Only time while ``active`` is counted.
    """

    def __init__(self) -> None:
        self.active = False
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._child: list[float] = []

    def reset(self) -> None:
        self.seconds = {k: 0.0 for k in self.seconds}
        self.calls = {k: 0 for k in self.calls}

    def _wrap(self, name: str, fn: Callable) -> Callable:
        self.seconds.setdefault(name, 0.0)
        self.calls.setdefault(name, 0)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            self._child.append(0.0)
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                total = time.perf_counter() - t
                children = self._child.pop()
                if self._child:
                    self._child[-1] += total
                if self.active:
                    self.seconds[name] += total - children
                    self.calls[name] += 1

        return timed

    @contextlib.contextmanager
    def patched(self, targets: list[tuple[str, Any, str]]) -> Iterator[PhaseProfiler]:
        """Wrap ``getattr(owner, attr)`` as phase ``name`` for each ``(name, owner, attr)``."""
        saved = [(owner, attr, owner.__dict__[attr]) for _, owner, attr in targets]
        try:
            for name, owner, attr in targets:
                setattr(owner, attr, self._wrap(name, getattr(owner, attr)))
            yield self
        finally:
            for owner, attr, original in reversed(saved):
                setattr(owner, attr, original)


def print_json_last(payload: dict[str, Any]) -> None:
    """The benchmark's figures as one JSON object: the very last stdout line."""
    print(json.dumps(payload, sort_keys=False), flush=True)


def add_sweep_arguments(p) -> None:
    """``--ray``, ``--ray-cpus`` and ``--cpus-per-run``: the benchmark's runs as Ray tasks."""
    p.add_argument("--ray", action="store_true",
                   help="run the grid's runs at once as Ray tasks (pip install -e '.[ray]'): on"
                   " a local Ray instance, or the cluster at RAY_ADDRESS when that is set")  # fmt: skip
    p.add_argument("--ray-cpus", type=int, default=None,
                   help="cores of the local Ray instance (default: all; ignored with RAY_ADDRESS)")  # fmt: skip
    p.add_argument("--cpus-per-run", type=float, default=1.0,
                   help="Ray CPUs each run reserves (runs at once = cores / this)")  # fmt: skip


def check_sweep_arguments(p, args) -> None:
    """Refuse ``--ray`` before any work when Ray is not installed (the error names the fix)."""
    if args.ray:
        from dip_core.run.ray_init import import_ray

        try:
            import_ray()
        except ImportError as exc:
            p.error(f"--ray: {exc}")


def run_calls(calls: dict[str, Callable[[], Any]], args) -> tuple[dict[str, Any], dict[str, str]]:
    """``calls``' results by name, and errors by name: one after another (the first error
    stops the benchmark), or with ``--ray`` at once as Ray tasks (a failed run is reported
    and the others go on). Prints how long the runs took."""
    t = time.perf_counter()
    if args.ray:
        from dip_core.run.sweep import run_on_ray

        sweep = run_on_ray(calls, num_cpus=args.ray_cpus, cpus_per_run=args.cpus_per_run)
        results, errors = sweep.results, sweep.errors
    else:
        results, errors = {name: fn() for name, fn in calls.items()}, {}
    args.runs_seconds = round(time.perf_counter() - t, 1)
    how = "at once on Ray" if args.ray else "one after another"
    print(f"{len(calls)} runs {how}: {args.runs_seconds:.0f} s, {len(errors)} failed", flush=True)
    return results, errors


def print_failures(errors: dict[str, str]) -> None:
    """The failed runs, one line each: which run, and its error."""
    for name, error in errors.items():
        print(f"FAILED {name}: {' | '.join(error.splitlines())}")
