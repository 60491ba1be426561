"""``dip-rl train`` and ``dip-rl eval``.

``dip-rl train`` with no arguments is the main job: it records the demos and diverse frames and
pre-trains the autoencoder when they are missing (reusing them when present), then runs a fully
automatic DIP-RL run and prints what it learned and where its outputs are.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from dip_core.cli.store import STORE_HELP, store_location
from dip_core.envs import add_env_arguments, env_data, parse_env_kwargs
from dip_core.registration import TREECHOP_ID
from dip_core.run import paths
from dip_core.run.config import TrainConfig, load_config
from dip_core.run.methods import METHODS
from dip_core.validation import describe


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser("train", help="train DIP-RL or a baseline (the main job)")
    train.add_argument(
        "--method",
        choices=tuple(METHODS),
        default=None,
        help="; ".join(f"{m.name}: {m.summary}" for m in METHODS.values()) + " (default dip)",
    )
    add_env_arguments(train)
    train.add_argument("--steps", type=int, default=None, help="env steps (default 20000)")
    train.add_argument("--seed", type=int, default=None)
    train.add_argument("--num-envs", type=int, default=None)
    train.add_argument("--run-dir", type=Path, default=None, help="default runs/<method>-<time>")
    train.add_argument("--resume", type=Path, default=None, metavar="RUN", help="continue a run")
    train.add_argument(
        "--config", type=Path, default=None, help="a TrainConfig JSON file (a run's config.json)"
    )
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="override a config field, e.g. --set dip.reward_every=5000 --set sac.lr=1e-4",
    )
    train.add_argument(
        "--teacher",
        default=None,
        metavar="PRESET",
        help="simulated teacher answering agent-vs-agent queries (oracle, noisy, stoch, equal,"
        " skip); tune with --set teacher.budget=200 --set teacher.selection=disagreement",
    )
    train.add_argument(
        "--store",
        type=store_location,
        default=None,
        help=f"preference store: {STORE_HELP} (default <run-dir>/store.sqlite; a resumed run"
        " keeps its own)",
    )
    train.add_argument("--labeler", action="store_true", help="serve the labeler web UI too")
    train.add_argument("--host", default="127.0.0.1",
                       help="labeler host (with --labeler); any but loopback is invite-only:"
                       " dip-rl invite")  # fmt: skip
    train.add_argument("--port", type=int, default=8080, help="labeler port (with --labeler)")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.add_argument(
        "--device", choices=("cpu", "cuda", "auto"), default=None,
        help="where the encoder, SAC and evaluation compute (default auto: CUDA when present)",
    )  # fmt: skip
    train.set_defaults(func=_train)

    ev = subparsers.add_parser("eval", help="roll a trained policy out, sampled and greedy")
    ev.add_argument("run", type=Path, help="a run folder")
    ev.add_argument(
        "--episodes", type=_positive, default=None,
        help="per kind (default: 100 held-out, 20 train)",
    )  # fmt: skip
    ev.add_argument("--split", choices=("heldout", "train", "both"), default="both")
    ev.add_argument("--seed", type=int, default=12345)
    ev.add_argument(
        "--device", choices=("cpu", "cuda", "auto"), default=None, help="default: the run's"
    )
    ev.set_defaults(func=_eval)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= 1")
    return value


def _apply_overrides(data: dict, items: list[str]) -> dict:
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. dip.reward_every=5000")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw  # a bare string
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return data


def build_config(args: argparse.Namespace) -> TrainConfig:
    """The run config from a base (file or defaults), flags and ``--set`` overrides."""
    data = load_config_file(args.config) if args.config else {}
    for flag, key in (("method", "method"), ("steps", "total_steps"), ("seed", "seed")):
        if getattr(args, flag) is not None:
            data[key] = getattr(args, flag)
    if args.num_envs is not None:
        data["num_envs"] = args.num_envs
    if args.device is not None:
        data["device"] = args.device
    if args.env is not None or args.env_kwargs is not None:
        env = data.get("env")
        env_id = args.env or (env.get("id", TREECHOP_ID) if isinstance(env, dict) else TREECHOP_ID)
        data["env"] = env_data(env_id, parse_env_kwargs(args.env_kwargs))
    if args.teacher is not None:
        from dip_core.reward.teacher import make_teacher

        data["teacher"] = make_teacher(args.teacher).model_dump()
    data = _apply_overrides(data, args.set)
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ValueError(describe(exc, "invalid run config", TrainConfig)) from exc


CONFIG_FILE_HINT = "expected a JSON object of TrainConfig fields, e.g. a run's config.json"


def load_config_file(path: Path) -> dict:
    """The config fields in a ``--config`` file: a JSON object of TrainConfig fields, or a
    run's ``config.json`` (its ``config`` entry). Anything else is refused in one line that
    names the file and says what was expected."""
    where = f"--config {path}"
    if path.is_dir():
        inside = path / "config.json"
        also = f"; that run's config is --config {inside}" if inside.is_file() else ""
        raise ValueError(f"{where}: is a folder, not a file ({CONFIG_FILE_HINT}){also}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{where}: no such file ({CONFIG_FILE_HINT})") from None
    except OSError as exc:
        raise ValueError(f"{where}: cannot be read ({exc.strerror or exc})") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{where}: not UTF-8 text (byte {exc.start}); {CONFIG_FILE_HINT}"
        ) from None
    if not text.strip():
        raise ValueError(f"{where}: the file is empty; {CONFIG_FILE_HINT}")
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{where}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno});"
            f" {CONFIG_FILE_HINT} (YAML and other formats are not read)"
        ) from None
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: holds a JSON {_json_kind(raw)}; {CONFIG_FILE_HINT}")
    if "config" not in raw:
        return raw
    if not isinstance(raw["config"], dict):
        raise ValueError(
            f"{where}: field 'config' is a JSON {_json_kind(raw['config'])}, expected an object"
            " (a run's config.json keeps its config fields there)"
        )
    return dict(raw["config"])


def _json_kind(value: object) -> str:
    """What a parsed JSON value is, in JSON's words."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    return {str: "string", list: "array", dict: "object"}[type(value)]


def prepare(cfg: TrainConfig, *, encoder: bool = True, data_seed: int | None = None) -> None:
    """Record demos / diverse frames and pre-train the encoder where missing (``encoder``:
    False for a resumed run that keeps its own). ``data_seed``: record other worlds and
    episodes, and pre-train with that seed (a benchmark's ``--data-seeds``); ``None``: the
    recording defaults, and the run's seed for the encoder."""
    from dip_core.cli.ae import data_seeds, ensure_encoder
    from dip_core.data.recording import DEMO_EPISODES, episodes_to_record, record_demos

    demo_seed = data_seeds(data_seed or 0)[0]
    if cfg.uses_demos and (episodes := episodes_to_record(cfg.demos, DEMO_EPISODES)) is not None:
        record_demos(cfg.demos, config=cfg.env, episodes=episodes, seed=demo_seed)
    if not encoder:
        return
    ensure_encoder(
        cfg.encoder, cfg.demos, cfg.diverse, cfg.ae,
        cfg.seed if data_seed is None else data_seed,
        env_cfg=cfg.env, device=cfg.device, data_seed=data_seed or 0,
    )  # fmt: skip


def supply_shortfall(cfg: TrainConfig) -> str | None:
    """Why the teacher cannot spend its budget in this run (None: it can). Rounds add the
    queries a teacher needs (:func:`~dip_core.reward.schedule.queries_for_round`), at most half the
    clip pool's segments each; a budget beyond that cap is not spendable."""
    from dip_core.reward.schedule import label_supply, round_steps

    supply, budget = label_supply(cfg)
    if cfg.teacher is None or budget <= supply:
        return None
    rounds = len(round_steps(cfg))
    if rounds == 0:
        return (
            f"the teacher may give {budget} answers but this run has no reward round (the first"
            f" is at step {cfg.dip.first_round_at}, after the run's {cfg.total_steps}); lower"
            " dip.first_round_at"
        )
    need = -(-budget // rounds)  # ceil
    return (
        f"the teacher may give {budget} answers but this run can ask only {supply} questions"
        f" ({rounds} reward rounds of at most {cfg.dip.clip_pool // 2} queries: half of"
        f" dip.clip_pool); set --set dip.clip_pool={2 * need} to spend it all"
    )


def check_store(location: Path | str | None) -> None:
    """Refuse a store the run could not open before anything slow runs (recording demos,
    pre-training the encoder): a mistyped URL or a stopped server fails in a second, not after
    minutes of preparation. A new SQLite file or an empty database is fine."""
    from dip_core.store import PreferenceStore
    from dip_core.store.pg import check_database
    from dip_core.store.urls import is_url

    if is_url(location):
        check_database(str(location))
    elif location is not None and Path(location).exists():
        PreferenceStore.open(location, create=False).close()


def check_demos(cfg: TrainConfig) -> None:
    """Refuse demos the run could not train on before anything slow runs (recording, the
    encoder's pre-training, generating worlds): a corrupt manifest or episode file, demos of
    another env, other settings or held-out worlds fail in a second, not after minutes of
    preparation. A missing dataset is fine (it is recorded), and so is a recording that
    stopped early (it is finished first, and checked as it is)."""
    from dip_core.data.demos import (
        MANIFEST_NAME,
        DatasetError,
        demo_score,
        load_manifest,
        open_run_demos,
    )
    from dip_core.data.recording import MIN_DEMO_SUCCESS, success_line

    if not cfg.uses_demos:
        return
    root = Path(cfg.demos)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: is a file, not a dataset folder; set field 'demos'")
    if not (root / MANIFEST_NAME).is_file() or load_manifest(root).unfinished:
        return
    ds = open_run_demos(root, cfg.env)
    for _ in ds:  # each episode read: checksums, arrays, shapes
        pass
    task = cfg.env.task()
    score = demo_score(ds.manifest, task)
    if score["success"] < MIN_DEMO_SUCCESS:
        print(
            f"warning: {root}: {success_line(score, task)}; a learner trained on demos that"
            " fail learns to fail",
            file=sys.stderr,
        )


_FIXED_ON_RESUME = {
    "method": "--method", "steps": "--steps", "seed": "--seed", "num_envs": "--num-envs",
    "run_dir": "--run-dir", "config": "--config", "set": "--set", "teacher": "--teacher",
    "env": "--env", "env_kwargs": "--env-kwargs",
}  # fmt: skip
"""Flags that would change a run's config: a resumed run keeps its own ``config.json``."""


def _refuse_changes_on_resume(args: argparse.Namespace) -> None:
    given = [flag for key, flag in _FIXED_ON_RESUME.items() if getattr(args, key, None)]
    if given:
        raise ValueError(
            f"--resume {args.resume} continues that run with its own config.json, so "
            f"{', '.join(given)} cannot change it; drop {'them' if len(given) > 1 else 'it'}, "
            "or start a new run (without --resume)"
        )


@contextlib.contextmanager
def _stop_on_signals(trainer) -> Iterator[list[int]]:
    """While the run trains, Ctrl-C (SIGINT) or SIGTERM asks it to stop at the end of the step
    under way with a checkpoint, and a second Ctrl-C quits at once. Once the last step is
    taken (the final evaluation) a signal acts as usual. Yields the list the caught signal's
    number goes into."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():  # handlers: main thread only
        yield caught
        return

    def handle(signum: int, frame) -> None:
        if trainer.steps_left == 0:
            raise KeyboardInterrupt
        caught.append(signum)
        trainer.request_stop()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print(
            f"\n{signal.Signals(signum).name}: stopping after this step with a checkpoint"
            " (Ctrl-C again quits at once, losing what came after the last checkpoint)",
            file=sys.stderr,
            flush=True,
        )

    previous = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield caught
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _train(args: argparse.Namespace) -> int:
    from dip_core.run.runs import RunDir
    from dip_core.run.trainer import Trainer, TrainingStopped

    if args.resume is not None:
        _refuse_changes_on_resume(args)
        cfg = load_config(args.resume)
        if args.device is not None:  # checkpoints load on either device
            cfg = cfg.model_copy(update={"device": args.device})
        run_dir = args.resume
        summary = Path(run_dir) / "summary.json"
        if summary.is_file():  # finished: say so and change nothing
            print(f"{run_dir}: this run is finished; nothing to resume (figures in {summary})")
            print(format_summary(json.loads(summary.read_text()), cfg))
            return 0
    else:
        cfg = build_config(args)
        run_dir = (
            args.run_dir or Path(paths.RUNS) / f"{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
    if args.labeler and not cfg.algo.learns_reward:
        learners = [m.name for m in METHODS.values() if m.learns_reward]
        raise ValueError(f"--labeler needs a method that learns from preferences: {learners}")
    run = RunDir(run_dir, store=args.store)
    if cfg.algo.learns_reward:
        check_store(run.store_location())
    check_demos(cfg)
    if cfg.algo.learns_reward and (short := supply_shortfall(cfg)) is not None:
        print(f"warning: {short}", file=sys.stderr)
    prepare(cfg, encoder=args.resume is None or run.encoder_of(cfg.encoder) != run.encoder)
    trainer = Trainer(cfg, run_dir, progress=not args.quiet, store=args.store)
    server = None
    if args.labeler:
        from labeler.server import LabelerServer

        Path(run_dir).mkdir(parents=True, exist_ok=True)
        server = LabelerServer(
            trainer.run.store_location(),
            args.host,
            args.port,
            Path(run_dir) / "metrics.jsonl",
            create=True,
            task=trainer.task,
        )
        print(f"labeler: {server.start()}")
    try:
        with _stop_on_signals(trainer) as caught:
            result = trainer.train(resume=args.resume is not None)
    except TrainingStopped as stop:
        print(
            f"stopped at step {stop.step} of {stop.total}; the checkpoint there keeps the run."
            f" Continue it with: dip-rl train --resume {stop.run_dir}",
            file=sys.stderr,
        )
        return 128 + (caught[0] if caught else signal.SIGINT)
    finally:
        if server is not None:
            server.stop()
    print(format_summary(result.summary(), cfg))
    return 0


def _threshold(task) -> str:
    t = task.success_threshold
    return f"{t:g}" if t != int(t) else str(int(t))


def _played(s: dict, held: Sequence[int]) -> str:
    """How many of the held-out worlds the evaluation played: "100 worlds", "20 of 100 worlds"."""
    played = (s.get("eval_heldout_sampled") or {}).get("worlds", len(held))
    return f"{len(held)} worlds" if played >= len(held) else f"{played} of {len(held)} worlds"


def _demos_row(d: dict, task) -> str:
    """The demos' own score, as the evaluation rows show the agent's."""
    m = task.metric
    return (
        f"{d['episodes']} episodes, mean {d[f'mean_{m}']:.2f} {m}, {100 * d['success']:.0f}%"
        f" reach {_threshold(task)} (what the learner imitates)"
    )


def format_summary(s: dict, cfg: TrainConfig) -> str:
    from dip_core.run.runs import RunDir

    task = cfg.env.task()
    m = task.metric

    def ev(name: str) -> str:
        e = s.get(name)
        if not e:
            return "-"
        value = e.get(f"mean_{m}")
        return f"mean {value:.2f} {m}, {100 * e['success']:.0f}% reach {_threshold(task)}"

    def row(split: str) -> str:
        return f"sampled {ev(f'eval_{split}_sampled')} | greedy {ev(f'eval_{split}_greedy')}"

    held = cfg.env.heldout_seeds
    run = Path(s["run_dir"])
    store = RunDir(run).store_location()  # a URL (store.url) or <run>/store.sqlite
    lines = [
        f"\n{cfg.method} run finished in {s['seconds']:.0f} s ({cfg.total_steps} env steps"
        f" of {task.env_id})",
        f"  training episodes : {s['training_episodes']}, mean {m}"
        f" {s[f'training_mean_{m}']:.2f}, max {s[f'training_max_{m}']:g}",
        f"  held-out worlds   : {row('heldout')}",
        f"                      ({_played(s, held)} never trained on, seeds {held[0]}-"
        f"{held[-1]}; sampled is the policy's way of acting)",
        f"  training worlds   : {row('train')}",
        *([f"  demos             : {_demos_row(s['demos'], task)}"] if s.get("demos") else []),
        f"  outputs           : {run}/ (config.json, metrics.jsonl, summary.json, checkpoints/, encoder/"
        + (
            (", store.url" if isinstance(store, str) else ", store.sqlite")
            if cfg.algo.learns_reward
            else ""
        )
        + ")",
    ]
    if cfg.algo.learns_reward:
        lines.append(f"  label it          : dip-rl label --store {store}")
        lines.append(f"  export prefs      : dip-rl export {store} --format jsonl OUT")
    return "\n".join(lines)


def load_policy(run_path: str | Path, device: str | None = None):
    """A run's config, last checkpoint folder, step encoder and SAC agent (``device``: the
    run's own by default). Raises ``FileNotFoundError`` before the first checkpoint."""
    import torch

    from dip_core.encoding.autoencoder import load_encoder
    from dip_core.encoding.step_encoder import run_encoder
    from dip_core.learner.sac import DiscreteSAC
    from dip_core.run.devices import resolve as resolve_device
    from dip_core.run.runs import RunDir

    cfg = load_config(run_path)
    run = RunDir(run_path)
    ckpt = run.latest_checkpoint()
    if ckpt is None:
        raise FileNotFoundError(f"{run_path}: no checkpoint yet (checkpoints/latest.json)")
    device = resolve_device(device or cfg.device)
    n_actions = len(cfg.env.task().action_names)
    encoder = run_encoder(load_encoder(run.encoder_of(cfg.encoder), device=device), cfg, n_actions)
    agent = DiscreteSAC(encoder.latent_dim, n_actions, cfg.sac, device, seed=cfg.seed)
    agent.load_state_dict(torch.load(ckpt / "agent.pt", map_location=device, weights_only=True))
    return cfg, ckpt, encoder, agent


def _eval(args: argparse.Namespace) -> int:
    from dip_core.run.evaluate import STUCK_FRAMES, STUCK_WINDOW, evaluate

    cfg, ckpt, encoder, agent = load_policy(args.run, args.device)
    task = cfg.env.task()
    splits = ("heldout", "train") if args.split == "both" else (args.split,)
    rows = []
    for split in splits:
        episodes = args.episodes or cfg.episodes_for(split) or 20
        for greedy in (False, True):
            r = evaluate(
                agent, encoder, cfg.env, episodes=episodes, greedy=greedy, seed=args.seed,
                split=split,
            )  # fmt: skip
            rows.append((split, "greedy" if greedy else "sampled", r))
    held = cfg.env.heldout_seeds
    setting = "procedural" if cfg.env.procedural else "fixed"
    print(f"{args.run} ({cfg.method} on {task.env_id}, checkpoint {ckpt.name}, {setting} worlds)")
    print(f"held-out worlds: seeds {held[0]}-{held[-1]}, never trained on")
    m, reach = task.metric, f"reach {_threshold(task)}"
    print(
        f"{'worlds':<9} {'actions':<8} {'episodes':>8} {f'mean {m}':>11} {'max':>5}"
        f" {reach:>9} {'mean steps':>10} {'stuck':>5}"
    )
    for split, name, r in rows:
        print(
            f"{split:<9} {name:<8} {len(r.returns):>8} {r.mean_return:>11.2f} {r.max_return:>5g}"
            f" {100 * r.success_rate(task.success_threshold):>8.0f}% {np.mean(r.lengths):>10.1f}"
            f" {r.stuck(task.success_threshold):>5}"
        )
    print(
        f"stuck: episodes that missed {reach} and showed at most {STUCK_FRAMES} distinct frames"
        f" in their last {STUCK_WINDOW} steps (a loop)"
    )
    return 0
