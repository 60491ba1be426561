"""Env steps/s of the full DIP-RL training loop next to raw TreeChop env steps/s, in one run.

Runs ``Trainer`` with ``TrainConfig()`` defaults (a shorter ``total_steps``, no evaluation) and
times only the steady state: from the first step the policy acts (after ``learning_starts`` and
the first reward round) to the end of the env loop. With the default reward cadence (a round every
2,500 steps) the default 6,000 steps hold two reward rounds and ~1,250 SAC updates in the window,
the same rounds-per-step and updates-per-step as a full run. Method calls are wrapped with
``time.perf_counter`` for a per-phase breakdown (exclusive time: reward training is not counted
again in its round). Raw env speed (one ``TreeChopEnv``, uniform random actions, resets
included) is measured before and after the loop; the ratio uses their mean.

Target: loop >= 40% of raw env speed. JSON key ``whole_run_ratio_to_raw``: the whole run's env steps/s
(random warm-up, every reward round and checkpoint; not the final evaluation) over raw env
steps/s (target >= 0.5; use ``--steps 20000`` for a default-length run; with ``--repeats`` the
median over the default runs, each listed in ``whole_run_ratios``). Also prints replay memory
per million transitions.
With ``--labeler`` the defaults run once more with the labeler served from the trainer's process
(as ``dip-rl train --labeler`` does) and one headless Chromium tab open on it: JSON key
``labeler_slowdown`` is 1 - (steps/s with the tab) / (steps/s without), target <= 0.05, and
``labeler_seconds`` says where the labeler's time went (playback ticks, clip pictures, status
refreshes, queue polls); the tab answers the pair on screen every 4 s, as a person would. The last stdout line is one JSON object with the figures.

    python benchmarks/train_speed.py                        # defaults: ~2-4 minutes on 2 cores
    python benchmarks/train_speed.py --update-every 8 --num-envs 8   # also measure a variant
    python benchmarks/train_speed.py --set reward.max_iters=200 --set sac.hidden=128
    python benchmarks/train_speed.py --labeler --micro-repeats 0     # the cost of an open tab
    python benchmarks/train_speed.py --labeler --labeler-tab none    # ... of the server alone
    python benchmarks/train_speed.py --labeler --labeler-tab idle    # ... of a tab left open
    python benchmarks/train_speed.py --labeler --repeats 3 --micro-repeats 0   # median of 3 pairs
    python benchmarks/train_speed.py --labeler --browser-idle       # the browser only on idle CPU

``--browser-idle`` runs every Chromium process under ``SCHED_IDLE`` (``chrt --idle``; ``nice``
does not hold: Chromium resets its threads' nice values), so it runs only on CPU the trainer
leaves idle: a stand-in for a labeller's browser on their own machine, which this benchmark
cannot have. The labeler's server, its clips, status panels and the answers still run in the
trainer's process as they do with a remote labeller.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from _common import (
    CHROMIUM,
    CHROMIUM_ARGS,
    PhaseProfiler,
    give_name,
    parse_set,
    print_json_last,
    raw_env_steps_per_s,
    with_overrides,
)

import dip_core.reward.preferences as preferences_mod
import dip_core.run.trainer as trainer_mod
from dip_core.cli.train import prepare
from dip_core.encoding.autoencoder import FrozenEncoder, load_encoder
from dip_core.encoding.step_encoder import run_encoder
from dip_core.envs.treechop.env import ACTION_NAMES, TreeChopEnv
from dip_core.learner.replay import EmbeddingReplay
from dip_core.learner.sac import DiscreteSAC
from dip_core.reward.preferences import PreferenceRounds
from dip_core.run.config import TrainConfig
from dip_core.run.runs import MetricsLog

TARGET_RATIO = 0.4
ROUND_KEYS = ("round", "pairs", "iterations", "seconds", "fit_seconds")
PHASES = [
    ("env step", TreeChopEnv, "step"),
    ("env reset", TreeChopEnv, "reset"),
    ("encoder", FrozenEncoder, "encode"),
    ("policy act", DiscreteSAC, "act"),
    ("replay add", EmbeddingReplay, "add"),
    ("batch sample", trainer_mod, "sample_mixed"),
    ("batch relabel", trainer_mod, "relabel"),
    ("rewards of new steps", trainer_mod, "rewards_of"),
    ("relabel buffers (swap)", trainer_mod, "refresh_rewards"),
    ("SAC update", DiscreteSAC, "update"),
    ("episode -> clip pool", PreferenceRounds, "add_episode"),
    ("reward round (pairs, store)", PreferenceRounds, "run"),
    ("reward training", preferences_mod, "train_reward"),
    ("metrics log", MetricsLog, "write"),
    ("checkpoint", trainer_mod.Trainer, "_checkpoint"),
]
"""(name, owner, attribute) of every timed phase; the rest of the window is loop overhead."""


class _Window:
    """Opens at the policy's first action (steady state), closes when the env loop returns."""

    def __init__(self, prof: PhaseProfiler) -> None:
        self.prof = prof
        self.trainer: Any = None
        self.t0 = self.t1 = 0.0
        self.step0 = self.step1 = 0
        self.loop_start = 0.0

    @contextlib.contextmanager
    def hooks(self) -> Any:
        act, loop = DiscreteSAC.act, trainer_mod.Trainer._loop
        window = self

        def first_act(agent, *args, **kwargs):
            if not window.prof.active and window.t1 == 0.0:
                window.prof.reset()
                window.prof.active = True
                window.t0, window.step0 = time.perf_counter(), window.trainer.step
            return act(agent, *args, **kwargs)

        def timed_loop(trainer):
            window.loop_start = time.perf_counter()
            try:
                return loop(trainer)
            finally:
                window.t1, window.step1 = time.perf_counter(), trainer.step
                window.prof.active = False

        DiscreteSAC.act, trainer_mod.Trainer._loop = first_act, timed_loop
        try:
            yield self
        finally:
            DiscreteSAC.act, trainer_mod.Trainer._loop = act, loop


LABELER_PARTS = [
    ("playback ticks", "labeler.session", "LabelSession", "tick"),
    ("clip pictures", "labeler.clips", "PairFrames", "sprite_uri"),
    ("status refresh", "labeler.session", "LabelSession", "refresh_status"),
    ("queue poll", "labeler.session", "LabelSession", "poll"),
]
"""(name, module, class, method) of the labeler's periodic work, timed in its own threads."""


ANSWER_EVERY_S = 4.0
"""The headless tab answers the pair on screen this often (a person labelling)."""


def _browser_cpu_seconds() -> float:
    """CPU seconds (user + system) used so far by every Chromium process on this machine."""
    total, tick = 0.0, os.sysconf("SC_CLK_TCK")
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if b"chrom" not in (proc / "cmdline").read_bytes()[:200]:
                continue
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


@contextlib.contextmanager
def _chromium(idle: bool):
    """The Chromium executable to launch; ``idle``: a wrapper that starts it under
    ``SCHED_IDLE``, which every process and thread it starts inherits."""
    if not idle:
        yield CHROMIUM
        return
    with tempfile.TemporaryDirectory(prefix="chromium-idle-") as tmp:
        wrapper = Path(tmp) / "chromium"
        wrapper.write_text(f'#!/bin/sh\nexec chrt --idle 0 {CHROMIUM} "$@"\n')
        wrapper.chmod(0o755)
        yield str(wrapper)


class _LabelerTab:
    """The labeler served in this process on the run's store, with one headless tab open.

    ``tab``: ``playing`` (clips play, as a person sees them; it answers every few seconds),
    ``paused`` (the tab pauses playback once; it still answers), ``idle`` (the tab stays open
    and answers nothing, a person away: the pair's clips hold after their loops) or ``none``
    (the server alone, no browser: e.g. a labeller on another machine)."""

    def __init__(self, run_dir: Path, tab: str = "playing", browser_idle: bool = False) -> None:
        self.run_dir = run_dir
        self.tab = tab
        self.browser_idle = browser_idle
        self.seconds: dict[str, float] = {name: 0.0 for name, *_ in LABELER_PARTS}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.answers = 0

    def _timed(self, name: str, fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                with self._lock:
                    self.seconds[name] += time.perf_counter() - t

        return wrapper

    def _browse(self, url: str) -> None:
        try:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as p, _chromium(self.browser_idle) as chromium:
                browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.goto(url)
                give_name(page, "bench")
                page.get_by_role("button", name="Undo last answer").wait_for(timeout=60_000)
                if self.tab == "paused":
                    page.get_by_role("button", name="Pause", exact=True).click()
                    page.get_by_role("button", name="Play", exact=True).wait_for(timeout=60_000)
                self._ready.set()
                answer = page.get_by_role("button", name="Left better", exact=True)
                while not self._stop.wait(ANSWER_EVERY_S):  # a person answering now and then
                    if self.tab != "idle" and answer.count():
                        answer.click(timeout=5_000)
                        self.answers += 1
                browser.close()
        except BaseException as exc:  # reported by __exit__
            self._error = exc
            self._ready.set()

    def __enter__(self) -> _LabelerTab:
        import importlib

        from labeler.server import LabelerServer

        self._patched = []
        for name, module, cls, attr in LABELER_PARTS:
            owner = getattr(importlib.import_module(module), cls)
            original = getattr(owner, attr)
            self._patched.append((owner, attr, original))
            setattr(owner, attr, self._timed(name, original))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.server = LabelerServer(
            self.run_dir / "store.sqlite", port=0, metrics_path=self.run_dir / "metrics.jsonl",
            create=True,
        )  # fmt: skip
        url = self.server.start()
        self._thread = threading.Thread(target=self._browse, args=(url,), daemon=True)
        if self.tab == "none":
            self._ready.set()
        else:
            self._thread.start()
        self._ready.wait(timeout=120)
        if self._error is not None:
            raise RuntimeError(f"headless tab failed: {self._error}") from self._error
        self.browser_cpu = -_browser_cpu_seconds()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.browser_cpu += _browser_cpu_seconds()
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=30)
        self.server.stop()
        for owner, attr, original in self._patched:
            setattr(owner, attr, original)


def measure_loop(
    cfg: TrainConfig,
    run_dir: Path,
    *,
    labeler: bool = False,
    tab: str = "playing",
    browser_idle: bool = False,
) -> dict[str, Any]:
    """Train ``cfg`` in ``run_dir`` with the phase profiler on; the steady-state figures.

    ``labeler``: with the labeler served on the run's store and a headless tab open on it (its
    Chromium under ``SCHED_IDLE`` if ``browser_idle``)."""
    prof = PhaseProfiler()
    window = _Window(prof)
    tab = _LabelerTab(run_dir, tab, browser_idle) if labeler else contextlib.nullcontext()
    cpu0 = os.times()
    with prof.patched(PHASES), window.hooks(), tab:
        trainer = trainer_mod.Trainer(cfg, run_dir, progress=False)
        window.trainer = trainer
        trainer.train()
    cpu1 = os.times()
    if window.t0 == 0.0:
        raise RuntimeError("the policy never acted: total_steps must exceed learning_starts")
    seconds = window.t1 - window.t0
    steps = window.step1 - window.step0
    phases = {k: v for k, v in prof.seconds.items() if prof.calls[k]}
    phases["loop overhead (other)"] = max(seconds - sum(phases.values()), 0.0)
    rows = MetricsLog.read(run_dir / "metrics.jsonl")
    lengths = [r["episode/length"] for r in rows if "episode/length" in r]
    rounds = [
        {k: r.get(f"reward/{k}") for k in ROUND_KEYS} | {"step": r["step"]}
        for r in rows
        if "reward/round" in r
    ]
    return {
        "steps_per_s": steps / seconds,
        "whole_loop_steps_per_s": window.step1 / (window.t1 - window.loop_start),
        "window_steps": steps,
        "window_start_step": window.step0,
        "window_seconds": seconds,
        "sac_updates": prof.calls.get("SAC update", 0),
        "reward_rounds": prof.calls.get("reward round (pairs, store)", 0),
        "phases_s": phases,
        "phase_calls": {k: prof.calls.get(k, 0) for k in phases},
        "mean_episode_length": float(np.mean(lengths)) if lengths else float("nan"),
        "replay_nbytes": trainer.replay.nbytes,
        "rounds": rounds,
        "labeler_seconds": dict(tab.seconds) if labeler else None,
        "labeler_answers": tab.answers if labeler else None,
        "browser_cpu_s": tab.browser_cpu if labeler else None,
        "process_cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
        "run_seconds": cpu1.elapsed - cpu0.elapsed,
    }


def replay_memory(latent_dim: int, num_envs: int, episode_length: float) -> dict[str, float]:
    """Replay bytes per million transitions (slots, and with one tail slot per episode)."""
    slots = 1_000_000
    nbytes = EmbeddingReplay(slots, latent_dim, num_envs).nbytes
    per_slot = nbytes / slots
    tails = 1.0 + 1.0 / episode_length if np.isfinite(episode_length) else 1.0
    return {
        "bytes_per_slot": per_slot,
        "mb_per_million_slots": nbytes / 1e6,
        "mb_per_million_transitions": per_slot * tails,
    }


def _median_ms(fn, repeats: int, budget_s: float = 2.0) -> float:
    """Median ms of ``fn()`` over ``repeats`` calls (fewer if they exceed ``budget_s``)."""
    fn()  # warm-up
    times: list[float] = []
    while len(times) < repeats and sum(times) < budget_s:
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def agent_input_dim(cfg: TrainConfig, encoder: FrozenEncoder) -> int:
    """Width of the embeddings the agent reads and the replay stores: the encoder's codes plus
    the run's extra dims, as the trainer builds them (not ``cfg.ae.latent_dim``)."""
    return run_encoder(encoder, cfg, len(ACTION_NAMES)).latent_dim


def micro_costs(
    cfg: TrainConfig, repeats: int, encoder: FrozenEncoder
) -> dict[str, dict[str, float]]:
    """Median ms of one SAC update (random batch) per hidden width and torch thread count, and of
    one encoder call per batch size (frames from a random-action episode)."""
    d, n_act, b = agent_input_dim(cfg, encoder), len(ACTION_NAMES), cfg.sac.batch_size
    g = torch.Generator().manual_seed(0)
    batch = SimpleNamespace(
        z=torch.randn(b, d, generator=g), a=torch.randint(0, n_act, (b,), generator=g),
        r=torch.randn(b, generator=g), z_next=torch.randn(b, d, generator=g), done=torch.zeros(b),
    )  # fmt: skip
    sac: dict[str, float] = {}
    threads = torch.get_num_threads()
    for n_threads in sorted({1, max(os.cpu_count() or 1, 1)}):
        torch.set_num_threads(n_threads)
        for hidden in (cfg.sac.hidden, cfg.sac.hidden // 2):
            sac_cfg = cfg.sac.model_copy(update={"hidden": hidden})
            agent = DiscreteSAC(d, n_act, sac_cfg, "cpu", seed=0)
            sac[f"d={d},hidden={hidden},threads={n_threads}"] = _median_ms(
                lambda a=agent: a.update(batch), repeats
            )
    torch.set_num_threads(1)
    frames = _random_frames(cfg, 64)
    enc = {f"batch={n}": _median_ms(lambda n=n: encoder.encode(frames[:n]), repeats) / n
           for n in (1, cfg.num_envs, 64)}  # fmt: skip
    torch.set_num_threads(threads)
    return {"sac_update_ms": sac, "encoder_ms_per_frame": enc}


def _random_frames(cfg: TrainConfig, n: int) -> np.ndarray:
    env = TreeChopEnv(cfg.env)
    rng = np.random.default_rng(0)
    frames = [env.reset(seed=0)[0]]
    while len(frames) < n:
        frames.append(env.step(int(rng.integers(len(ACTION_NAMES))))[0])
    return np.stack(frames)


def print_micro(m: dict[str, dict[str, float]]) -> None:
    print("\nisolated costs (median; the loop above runs torch with TrainConfig.threads):")
    for key, ms in m["sac_update_ms"].items():
        print(f"  SAC update, {key:<28} {ms:>7.2f} ms")
    for key, ms in m["encoder_ms_per_frame"].items():
        print(f"  encoder per frame, {key:<15} {ms:>7.3f} ms")


def _variant_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The variant's config overrides from the flags (empty: measure the defaults only)."""
    flags = {
        "update_every": args.update_every,
        "num_envs": args.num_envs,
        "sac.hidden": args.sac_hidden,
        "reward.max_iters": args.reward_max_iters,
    }
    return {k: v for k, v in flags.items() if v is not None} | parse_set(args.set)


def _base_config(args: argparse.Namespace) -> TrainConfig:
    """``TrainConfig()`` with the run length, seed, no evaluation, and the encoder flags."""
    overrides: dict[str, Any] = {"total_steps": args.steps, "eval_episodes": 0, "seed": args.seed}
    if args.encoder:
        overrides["encoder"] = args.encoder
    if args.ae_steps is not None:
        overrides["ae.steps"] = args.ae_steps
    return with_overrides(TrainConfig(), overrides)


def print_breakdown(name: str, r: dict[str, Any], raw: float) -> None:
    s = r["window_seconds"]
    print(
        f"\n[{name}] steady state: {r['window_steps']} env steps in {s:.1f} s ="
        f" {r['steps_per_s']:.0f} steps/s = {100 * r['steps_per_s'] / raw:.0f}% of raw env"
        f" ({r['sac_updates']} SAC updates, {r['reward_rounds']} reward rounds in the window;"
        f" whole loop incl. world generation, random warm-up and first round"
        f" {r['whole_loop_steps_per_s']:.0f} steps/s)"
    )
    print(f"  env step + reset take {100 * _env_share(r):.0f}% of the loop's time (= loop speed"
          " / the env's own speed inside the loop)")  # fmt: skip
    for rd in r["rounds"]:
        where = "in the window" if rd["step"] > r["window_start_step"] else "before the window"
        print(f"  reward round {rd['round']} at step {rd['step']} ({where}): {rd['pairs']} pairs,"
              f" {rd['iterations']} iterations, fit {rd['fit_seconds']:.2f} s, round"
              f" {rd['seconds']:.2f} s")  # fmt: skip
    print(f"  {'phase':<28} {'seconds':>8} {'share':>6} {'ms/env step':>11} {'calls':>7}")
    for phase, sec in sorted(r["phases_s"].items(), key=lambda kv: -kv[1]):
        calls = r["phase_calls"].get(phase, 0)
        print(
            f"  {phase:<28} {sec:>8.2f} {100 * sec / s:>5.1f}% {1e3 * sec / r['window_steps']:>11.3f}"
            f" {calls if calls else '-':>7}"
        )


def print_summary(rows: list[tuple[str, TrainConfig, dict[str, Any]]], raw: float) -> None:
    print(f"\n{'setting':<10} {'num_envs':>8} {'upd_every':>9} {'sac_hidden':>10}"
          f" {'rew_iters':>9} {'steps/s':>8} {'x raw':>6} {'env share':>9} {'target':>7}")  # fmt: skip
    for name, cfg, r in rows:
        ratio = r["steps_per_s"] / raw
        ok = "met" if ratio >= TARGET_RATIO else "MISSED"
        print(
            f"{name:<10} {cfg.num_envs:>8} {cfg.update_every:>9} {cfg.sac.hidden:>10}"
            f" {cfg.reward.max_iters:>9} {r['steps_per_s']:>8.0f} {ratio:>6.2f}"
            f" {_env_share(r):>9.2f} {ok:>7}"
        )
    print("x raw: loop / raw env steps/s (mean of before and after); env share: env step+reset"
          " time / loop time")  # fmt: skip


def _labeler_figures(
    rows: list[tuple[str, TrainConfig, dict[str, Any]]], tab_mode: str, browser_idle: bool
) -> dict[str, Any]:
    """``labeler_slowdown`` and ``labeler_seconds`` (printed too); empty without ``--labeler``."""
    plains = [r for name, _, r in rows if name == "default"]
    tabs = [r for name, _, r in rows if name == "labeler"]
    if not tabs:
        return {}
    pairs = list(zip(plains, tabs, strict=True))  # run back to back, in this order
    slowdowns = [1.0 - t["steps_per_s"] / p["steps_per_s"] for p, t in pairs]
    wholes = [1.0 - t["whole_loop_steps_per_s"] / p["whole_loop_steps_per_s"] for p, t in pairs]
    slowdown, whole = float(np.median(slowdowns)), float(np.median(wholes))
    what = {"playing": "one open tab playing clips", "paused": "one open tab, playback paused",
            "idle": "one open tab nobody answers in", "none": "the server alone (no tab)"
            }[tab_mode]  # fmt: skip
    if browser_idle and tab_mode != "none":
        what += " (Chromium on idle CPU only)"
    each = ", ".join(f"{p['steps_per_s']:.0f} -> {t['steps_per_s']:.0f}" for p, t in pairs)
    print(f"\nlabeler with {what}: steps/s in the steady state {each} (median slowdown"
          f" {slowdown:.1%} over {len(pairs)} pair(s) of runs, target <= 5%); whole loop"
          f" {whole:.1%}")  # fmt: skip
    answers = sum(t["labeler_answers"] for t in tabs)
    print(f"  the tab answered {answers} pairs (one every {ANSWER_EVERY_S:.0f} s when one was"
          " shown)")  # fmt: skip
    browser = sum(t["browser_cpu_s"] for t in tabs)
    extra_cpu = sum(t["process_cpu_s"] - p["process_cpu_s"] for p, t in pairs)
    run_s = sum(t["run_seconds"] for t in tabs)
    print(f"  CPU over the runs with the labeler ({run_s:.0f} s on {os.cpu_count()} cores):"
          f" Chromium {browser:.1f} s; the trainer's process {extra_cpu:+.1f} s against the"
          " runs without it")  # fmt: skip
    seconds = {k: sum(t["labeler_seconds"][k] for t in tabs) for k in tabs[0]["labeler_seconds"]}
    for name, sec in seconds.items():
        print(f"  {name:<16} {sec:6.2f} s in the labeler's threads over the runs")
    return {
        "labeler_tab": tab_mode,
        "labeler_browser_idle": browser_idle and tab_mode != "none",
        "labeler_slowdown": round(slowdown, 4),
        "labeler_slowdowns": [round(x, 4) for x in slowdowns],
        "labeler_whole_loop_slowdown": round(whole, 4),
        "labeler_seconds": {k: round(v, 3) for k, v in seconds.items()},
        "labeler_answers": answers,
        "labeler_browser_cpu_s": round(browser, 2),
        "labeler_process_extra_cpu_s": round(extra_cpu, 2),
    }


def _env_share(r: dict[str, Any]) -> float:
    env_s = r["phases_s"].get("env step", 0.0) + r["phases_s"].get("env reset", 0.0)
    return env_s / r["window_seconds"]


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=6000, help="total_steps of each timed run")
    p.add_argument("--env-steps", type=int, default=3000, help="steps of each raw env timing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encoder", default=None, help="encoder folder (default: TrainConfig's)")
    p.add_argument("--ae-steps", type=int, default=None,
                   help="AE steps if the encoder must be trained (default: AEConfig's)")  # fmt: skip
    p.add_argument("--micro-repeats", type=int, default=30, help="0: skip the isolated costs")
    p.add_argument("--out", type=Path, default=None, help="keep the run folders here")
    p.add_argument(
        "--labeler",
        action="store_true",
        help="also run the defaults with the labeler and one headless tab open",
    )
    p.add_argument("--repeats", type=int, default=1,
                   help="run the settings this many times, interleaved; the labeler's slowdown is"
                   " the median over back-to-back pairs")  # fmt: skip
    p.add_argument("--labeler-tab", choices=("playing", "paused", "idle", "none"),
                   default="playing", help="with --labeler: the tab plays clips and answers"
                   " (default), pauses them, stays open unanswered, or there is no tab (the"
                   " labeler server alone)")  # fmt: skip
    p.add_argument("--browser-idle", action="store_true",
                   help="with --labeler: run the tab's Chromium under SCHED_IDLE, only on CPU the"
                   " trainer leaves idle (a stand-in for a browser on another machine)")  # fmt: skip
    g = p.add_argument_group("variant: measured next to the defaults when any is given")
    g.add_argument("--update-every", type=int, default=None)
    g.add_argument("--num-envs", type=int, default=None)
    g.add_argument("--sac-hidden", type=int, default=None)
    g.add_argument("--reward-max-iters", type=int, default=None)
    g.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="any other TrainConfig override, e.g. --set dip.reward_every=5000")  # fmt: skip
    return p.parse_args()


def _result_json(name: str, cfg: TrainConfig, r: dict[str, Any], raw: float) -> dict[str, Any]:
    keep = ("steps_per_s", "whole_loop_steps_per_s", "window_steps", "window_seconds",
            "sac_updates", "reward_rounds")  # fmt: skip
    return {
        "setting": name,
        "overrides": {},
        "ratio_to_raw": round(r["steps_per_s"] / raw, 3),
        "whole_run_ratio_to_raw": round(r["whole_loop_steps_per_s"] / raw, 3),
        "meets_target": r["steps_per_s"] / raw >= TARGET_RATIO,
        "env_share": round(_env_share(r), 3),
        "rounds": r["rounds"],
        **{k: round(r[k], 2) if isinstance(r[k], float) else r[k] for k in keep},
        "phases_s": {k: round(v, 3) for k, v in r["phases_s"].items()},
        "num_envs": cfg.num_envs,
        "update_every": cfg.update_every,
    }


def main() -> None:
    args = _parse_args()
    base = _base_config(args)
    variant = _variant_overrides(args)
    configs = [("default", base)] + (
        [("variant", with_overrides(base, variant))] if variant else []
    )
    if args.labeler:
        configs.append(("labeler", base))
    configs = configs * args.repeats  # interleaved: default, [variant], [labeler], default, ...
    prepare(base)
    raw_before = raw_env_steps_per_s(base.env, args.env_steps, args.seed)
    rows = []
    with tempfile.TemporaryDirectory(prefix="train-speed-") as tmp:
        root = args.out or Path(tmp)
        for name, cfg in configs:
            run_dir = root / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
            r = measure_loop(
                cfg, run_dir, labeler=name == "labeler", tab=args.labeler_tab,
                browser_idle=args.browser_idle,
            )  # fmt: skip
            rows.append((name, cfg, r))
    raw_after = raw_env_steps_per_s(base.env, args.env_steps, args.seed + 1)
    raw = (raw_before + raw_after) / 2
    print(f"raw TreeChopEnv, random actions: {raw_before:.0f} steps/s before, {raw_after:.0f}"
          f" after the loop runs (mean {raw:.0f}); target loop >= {TARGET_RATIO:.0%} of it")  # fmt: skip
    for name, _, r in rows:
        print_breakdown(name, r, raw)
    print_summary(rows, raw)
    encoder = load_encoder(base.encoder)
    mem = replay_memory(
        agent_input_dim(base, encoder), base.num_envs, rows[0][2]["mean_episode_length"]
    )
    print(
        f"\nreplay memory: {mem['bytes_per_slot']:.0f} B/slot -> {mem['mb_per_million_slots']:.0f}"
        f" MB per million slots, {mem['mb_per_million_transitions']:.0f} MB per million"
        f" transitions with one tail slot per episode (mean episode"
        f" {rows[0][2]['mean_episode_length']:.0f} steps)"
    )
    micro = micro_costs(base, args.micro_repeats, encoder) if args.micro_repeats else {}
    if micro:
        print_micro(micro)
    results = [_result_json(name, cfg, r, raw) for name, cfg, r in rows]
    for result in results:
        if result["setting"] == "variant":
            result["overrides"] = variant
    labeler = _labeler_figures(rows, args.labeler_tab, args.browser_idle)
    # With --repeats, the median over the default runs: the first run of a process is often slow.
    whole = [r["whole_run_ratio_to_raw"] for r in results if r["setting"] == "default"]
    print_json_last(
        labeler
        | {
            "benchmark": "train_speed",
            "raw_env_steps_per_s": round(raw, 1),
            "whole_run_ratio_to_raw": round(float(np.median(whole)), 3),
            "whole_run_ratios": whole,
            "raw_env_before_after": [round(raw_before, 1), round(raw_after, 1)],
            "target_ratio": TARGET_RATIO,
            "runs": results,
            "replay_mb_per_million_transitions": round(mem["mb_per_million_transitions"], 1),
            "replay_bytes_per_slot": mem["bytes_per_slot"],
            "isolated_ms": {k: {n: round(v, 3) for n, v in d.items()} for k, d in micro.items()},
        }
    )


if __name__ == "__main__":
    main()
