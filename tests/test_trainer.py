"""The training harness: task-reward isolation, resume after a kill, CLI, and BC/eval."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from dip_core.cli import main as cli_main
from dip_core.data.recording import record_demos
from dip_core.encoding.autoencoder import AEConfig, Autoencoder, load_encoder, save_autoencoder
from dip_core.envs.treechop.env import TreeChopConfig, TreeChopEnv
from dip_core.learner.sac import SACConfig
from dip_core.reward.model import RewardConfig
from dip_core.reward.teacher import PRESETS, make_teacher
from dip_core.run import metric_keys
from dip_core.run.config import DipConfig, TrainConfig, load_config
from dip_core.run.runs import MetricsLog
from dip_core.run.trainer import REFIT_MIN_STEPS, Trainer
from dip_core.store import PreferenceStore

TINY_AE = AEConfig(arch="conv", num_filters=8, num_layers=2, latent_dim=16, steps=1)
"""An untrained tiny encoder: random conv features are enough to test the harness."""
TEST_ENV = TreeChopConfig(train_worlds=40, heldout_worlds=8)
"""Procedural worlds, a small pool (every world a run may see is generated when it starts)."""
FIXED_ENV = TreeChopConfig(worlds="fixed")


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("assets")
    record_demos(root / "demos", episodes=5, config=TEST_ENV, progress=False)
    record_demos(root / "demos_fixed", episodes=5, config=FIXED_ENV, progress=False)
    cfg = TINY_AE
    with torch.random.fork_rng():
        torch.manual_seed(0)
        save_autoencoder(Autoencoder(cfg), cfg, root / "encoder")
    return {
        "demos": str(root / "demos"),
        "demos_fixed": str(root / "demos_fixed"),
        "encoder": str(root / "encoder"),
    }


def small_config(assets: dict[str, str], **overrides) -> TrainConfig:
    base = TrainConfig(
        demos=assets["demos"],
        encoder=assets["encoder"],
        env=TEST_ENV,
        ae=TINY_AE,
        total_steps=600,
        num_envs=2,
        vector="sync",  # in-process, so tests can patch TreeChopEnv.step
        learning_starts=200,
        update_every=4,
        eval_episodes=0,
        eval_train_episodes=0,
        checkpoint_every=10_000,
        sac=SACConfig(batch_size=32, hidden=32),
        reward=RewardConfig(hidden=16, max_iters=20, eval_every=10, ensemble_size=2),
        dip=DipConfig(first_round_at=250, reward_every=200, pairs_per_round=24, clip_pool=8),
    )
    return base.model_copy(update=overrides)


def _params(trainer: Trainer) -> list[torch.Tensor]:
    out = [p.detach().clone() for p in trainer.agent.actor.parameters()]
    out += [p.detach().clone() for p in trainer.agent.q.parameters()]
    if trainer.reward_model is not None:
        out += [p.detach().clone() for p in trainer.reward_model.parameters()]
    return out


def _losses(run_dir: Path) -> list[dict]:
    return [
        {k: v for k, v in row.items() if k.startswith(("losses/", "episode/", "reward/train"))}
        for row in MetricsLog.read(run_dir / "metrics.jsonl")
    ]


@pytest.mark.parametrize("method", ["dip", "sqil"])
def test_learner_cannot_read_task_reward(
    assets, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, method: str
) -> None:
    cfg = small_config(assets, method=method)
    plain = Trainer(cfg, tmp_path / "plain", progress=False)
    plain.train()
    original_step = TreeChopEnv.step
    noise = np.random.default_rng(123)

    def scrambled_step(self, action):
        obs, reward, terminated, truncated, info = original_step(self, action)
        info["task_reward"] = float(noise.normal() * 10)
        info["logs"] = int(noise.integers(0, 50))  # the running count is task reward too
        return obs, reward, terminated, truncated, info

    monkeypatch.setattr(TreeChopEnv, "step", scrambled_step)
    scrambled = Trainer(cfg, tmp_path / "scrambled", progress=False)
    scrambled.train()
    assert plain.agent.updates > 50
    a, b = _params(plain), _params(scrambled)
    assert len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))

    def learner(run: str) -> list[dict]:  # episode/logs reports the (scrambled) count
        return [
            {k: v for k, v in r.items() if k != "episode/logs"} for r in _losses(tmp_path / run)
        ]

    assert learner("plain") == learner("scrambled")
    logged = [r.get("episode/logs") for r in _losses(tmp_path / "scrambled")]
    assert logged != [r.get("episode/logs") for r in _losses(tmp_path / "plain")]
    # the scrambled rewards did reach the replay (evaluation column), so the check had teeth
    assert not np.array_equal(plain.replay.env_reward, scrambled.replay.env_reward)


def test_stored_rewards_are_the_current_reward_models(assets, tmp_path: Path) -> None:
    from dip_core.learner.mixing import learned_reward, model_reward, relabel, sample_mixed

    trainer = Trainer(small_config(assets), tmp_path / "run", progress=False)
    trainer.train()
    assert trainer.rounds is not None and trainer.rounds.rounds == 2
    assert trainer.reward_model is not None
    mixed = sample_mixed(trainer.replay, trainer.demos, 512, 0.5, np.random.default_rng(0))
    stored = relabel(mixed, model_reward)
    live = learned_reward(trainer.reward_model)(stored)
    assert float(stored.r.std()) > 0.1  # real rewards, not the zeros of an unset column
    torch.testing.assert_close(stored.r, live, rtol=1e-4, atol=1e-4)


def test_the_step_inputs_reach_replay_demos_and_evaluation(assets, tmp_path: Path) -> None:
    cfg = small_config(assets, eval_episodes=2, eval_train_episodes=0)
    assert cfg.changed_flag and cfg.previous_action and cfg.revisits  # the defaults
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    trainer.train()
    d, n_act = TINY_AE.latent_dim, 6
    assert trainer.agent.emb_dim == d + n_act + 2 and trainer.replay.emb.shape[-1] == d + n_act + 2
    emb, valid = trainer.replay.emb, trainer.replay.valid
    flags = emb[..., -1][valid].astype(np.float32)
    assert set(np.unique(flags).tolist()) == {0.0, 1.0}  # random play stands still at times
    # A step flagged unchanged has the embedding of the step before it.
    env, slot = np.nonzero(valid[:, 1:] & valid[:, :-1] & (emb[:, 1:, -1] == 0))
    assert env.size > 0
    now = emb[env, slot + 1, :d].astype(np.float32)
    before = emb[env, slot, :d].astype(np.float32)
    np.testing.assert_allclose(now, before, atol=2e-3)
    # Within an episode, the previous-action one-hot is the action stored one slot earlier.
    env, slot = np.nonzero(valid[:, 1:] & valid[:, :-1])
    one_hot = emb[env, slot + 1, d : d + n_act].astype(np.float32)
    starts = one_hot.sum(1) == 0  # a new episode began in this slot
    assert (one_hot.sum(1)[~starts] == 1).all() and (~starts).mean() > 0.9
    assert (one_hot[~starts].argmax(1) == trainer.replay.act[env, slot][~starts]).all()
    assert trainer.demos is not None
    demo = trainer.demos.emb[0].astype(np.float32)
    first = trainer.demos.episode_starts
    assert (demo[first, -1] == 1.0).all() and (demo[first, d : d + n_act] == 0).all()
    assert (demo[trainer.demos.valid[0], -1] == 0.0).any()  # noisy demos stand still too
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["eval_heldout_greedy"]["episodes"] == 2


def test_revisits_reach_replay_and_start_at_zero_in_each_episode(assets, tmp_path: Path) -> None:
    cfg = small_config(assets, method="dip", total_steps=400, eval_episodes=1)  # revisits: default
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    trainer.train()
    d, n_act = TINY_AE.latent_dim, 6
    assert trainer.agent.emb_dim == d + n_act + 2
    emb, valid = trainer.replay.emb, trainer.replay.valid
    revisit = emb[..., d + n_act][valid].astype(np.float32)
    assert revisit.min() == 0.0 and revisit.max() > 0.0  # random play comes back to frames
    # An episode's first slot (no previous action) has never been seen before.
    starts = valid & (emb[..., d : d + n_act].sum(-1) == 0)
    assert starts.any() and (emb[..., d + n_act][starts] == 0).all()
    # An unchanged frame is a revisit.
    still = valid & (emb[..., -1] == 0)
    assert (emb[..., d + n_act][still] > 0).all()


def test_sac_baseline_does_read_task_reward(
    assets, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = small_config(assets, method="sac", total_steps=400)
    plain = Trainer(cfg, tmp_path / "plain", progress=False)
    plain.train()
    original_step = TreeChopEnv.step

    def scrambled_step(self, action):
        obs, reward, terminated, truncated, info = original_step(self, action)
        info["task_reward"] = 5.0
        return obs, reward, terminated, truncated, info

    monkeypatch.setattr(TreeChopEnv, "step", scrambled_step)
    scrambled = Trainer(cfg, tmp_path / "scrambled", progress=False)
    scrambled.train()
    a, b = _params(plain), _params(scrambled)
    assert not all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_dip_run_writes_store_metrics_and_checkpoint(assets, tmp_path: Path) -> None:
    from dip_core.store import PreferenceStore

    source = tmp_path / "encoder"  # a copy the test may delete
    shutil.copytree(assets["encoder"], source)
    # a reward fit long enough to fit its pairs (20 iterations leave it at its initial guess)
    fit = RewardConfig(hidden=16, max_iters=200, eval_every=10, ensemble_size=2)
    cfg = small_config(
        assets, eval_episodes=3, eval_train_episodes=2, encoder=str(source), reward=fit
    )
    result = Trainer(cfg, tmp_path / "run", progress=False).train()
    rows = MetricsLog.read(tmp_path / "run" / "metrics.jsonl")
    rounds = [r for r in rows if "reward/round" in r]
    assert [r["reward/round"] for r in rounds] == [1, 2]
    # each round fits its pairs (demo better: the tiny encoder tells demos from agent frames)
    assert all(r["reward/train_acc"] > 0.9 for r in rounds), rounds
    assert "reward/drift" not in rounds[0]  # no earlier round to compare with
    # the second round starts from the first's model: it moves, but keeps most of its ranking
    assert rounds[1]["reward/drift_spearman"] > 0.5 and rounds[1]["reward/drift"] > 0
    assert "reward/logged_agent_segments" in rounds[1]  # scored from the second round on
    # The metrics other programs read (dip_core.run.metric_keys) are named as declared: what every
    # round writes, the phases and the episodes (human-label figures need human labels, the
    # held-out diagnostics a held-out split: other tests cover them).
    every_round = {metric_keys.HOLDOUT_ACC, metric_keys.RETRAINED_AT}
    every_round.add(metric_keys.diagnostic_key("agent_preferred"))
    assert every_round <= set(metric_keys.STATUS_KEYS)
    assert all(every_round <= r.keys() for r in rounds)
    assert [r[metric_keys.RUN_PHASE] for r in rows if metric_keys.RUN_PHASE in r] == [
        "last_round_done",
        "evaluating",
        "finished",
    ]
    assert any(metric_keys.episode_key("logs") in r for r in rows)
    assert any("losses/qf" in r for r in rows)
    with PreferenceStore.open(tmp_path / "run" / "store.sqlite") as store:
        stats = store.stats()
    assert stats.pairs_by_kind.get("auto", 0) >= 2 * cfg.dip.pairs_per_round
    assert load_config(tmp_path / "run") == cfg
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == cfg.total_steps
    held = result.evals["eval_heldout_sampled"]
    assert held.split == "heldout" and set(held.world_seeds) == set(TEST_ENV.heldout_seeds[:3])
    assert summary["eval_heldout_greedy"]["episodes"] == 3
    assert summary["eval_train_sampled"]["episodes"] == 2
    assert all(s in TEST_ENV.train_seeds for s in result.evals["eval_train_greedy"].world_seeds)
    assert summary["worlds"] == {
        "env_id": "dip_core/TreeChop-v0",
        "setting": "procedural",
        "logs_target": 4,
        "train_seeds": [TEST_ENV.train_seeds[0], TEST_ENV.train_seeds[-1]],
        "heldout_seeds": [TEST_ENV.heldout_seeds[0], TEST_ENV.heldout_seeds[-1]],
        "validation_seeds": [TEST_ENV.validation_seeds[0], TEST_ENV.validation_seeds[-1]],
        "split_by": "content",
    }
    with pytest.raises(FileExistsError, match="--resume"):
        Trainer(cfg, tmp_path / "run", progress=False).train()
    # the run keeps its own encoder: a retrained or lost source changes nothing for it
    kept = tmp_path / "run" / "encoder"
    for name in ("config.json", "encoder.pt"):
        assert (kept / name).read_bytes() == (source / name).read_bytes()
    shutil.rmtree(source)
    with pytest.raises(FileNotFoundError, match="no trained autoencoder here"):
        load_encoder(source)
    assert Trainer(cfg, tmp_path / "run", progress=False).encoder.latent_dim > 0
    args = ["eval", str(tmp_path / "run"), "--episodes", "1", "--split", "heldout"]
    assert cli_main(args) == 0


def test_bc_imitates_demo_actions(assets, tmp_path: Path) -> None:
    # the paper's world: there the expert's action follows from the frame (in a new world it
    # often heads for a tree out of view)
    cfg = small_config(
        assets, method="bc", bc_steps=1500, env=FIXED_ENV, demos=assets["demos_fixed"]
    )
    trainer = Trainer(cfg, tmp_path / "bc", progress=False)
    trainer.train()
    demos = trainer.demos
    assert demos is not None
    batch = demos.sample(256, np.random.default_rng(0))
    pred = trainer.agent.act(batch.z, greedy=True, rng=np.random.default_rng(0))
    majority = np.bincount(batch.a, minlength=6).max() / len(batch.a)
    assert (pred == batch.a).mean() > majority + 0.15  # well above always-the-commonest-action


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "dip_core.cli", "train", "--quiet", *args]


def _cli_run(cfg: TrainConfig, tmp_path: Path) -> tuple[list[str], Path, dict[str, str]]:
    """The command that trains ``cfg`` into ``tmp_path/run`` in a new process, the run folder,
    and the environment to run it in."""
    (tmp_path / "cfg.json").write_text(json.dumps({"config": cfg.model_dump(mode="json")}))
    run = tmp_path / "run"
    cmd = _cli("--config", str(tmp_path / "cfg.json"), "--run-dir", str(run))
    return cmd, run, dict(os.environ, OMP_NUM_THREADS="1")


def test_new_answers_refit_the_reward_before_the_next_round(assets, tmp_path: Path) -> None:
    """``dip.refit_answers``: the teacher's answers to the first round's queries reach a fit
    (and the agent's rewards) between rounds, not only at the next round."""
    cfg = small_config(
        assets, total_steps=2200, teacher=make_teacher("oracle", labels_per_1000_steps=50),
        teacher_every=100,
        dip=DipConfig(first_round_at=500, reward_every=1500, pairs_per_round=24, clip_pool=8,
                      refit_answers=1),
    )  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    trainer.train()
    rows = MetricsLog.read(tmp_path / "run" / "metrics.jsonl")
    rounds = [r for r in rows if "reward/round" in r]
    refits = [r for r in rows if "reward/refits" in r]
    assert [r["step"] for r in rounds] == [500, 2000]
    assert rounds[0][metric_keys.ANSWERS_TRAINED] == 0  # no answers before the first queries
    assert refits, "no refit between the rounds"
    first = refits[0]
    assert 500 + REFIT_MIN_STEPS <= first["step"] <= 2000 - REFIT_MIN_STEPS
    assert first["step"] % REFIT_MIN_STEPS == 0 and first["reward/refits"] == 1
    assert first[metric_keys.ANSWERS_TRAINED] >= 1  # the answer it was for is in the fit
    assert "reward/round" not in first  # a refit is no round: the schedule stays
    assert trainer.rounds.refits == len(refits)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_teacher_preset_labels_during_a_run(assets, tmp_path: Path, preset: str) -> None:
    """Each preset answers through the store while the run goes on (myopic needs step rewards)."""
    cfg = small_config(
        assets, total_steps=800, teacher=make_teacher(preset, labels_per_1000_steps=50),
        teacher_every=100,
    )  # fmt: skip
    Trainer(cfg, tmp_path / preset, progress=False).train()
    with PreferenceStore.open(tmp_path / preset / "store.sqlite", create=False) as st:
        answers = [
            h for hist in st.histories().values() for h in hist
            if h.source == "teacher" and h.kind == "label"
        ]  # fmt: skip
    assert answers and {h.labeler for h in answers} == {f"teacher-{preset}"}
    choices = {h.choice for h in answers}
    if preset in ("skip", "equal", "oracle", "noisy", "mistake"):
        # most segments collect no log: exact ties get "skip" or (the rest) "equal"
        assert ("skip" if preset == "skip" else "equal") in choices
    else:
        assert choices <= {"left", "right"}


def test_resume_before_the_first_step_checkpoint_continues_from_a_timed_one(
    assets, tmp_path: Path
) -> None:
    """Step-based checkpoints come every 10,000 steps; a kill at step ~1,000 still loses little."""
    cfg = small_config(assets, total_steps=2400, checkpoint_seconds=0.5, vector="async")
    assert cfg.checkpoint_every > cfg.total_steps
    cmd, run, env = _cli_run(cfg, tmp_path)
    proc = subprocess.Popen(
        cmd,
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    pointer = run / "checkpoints" / "latest.json"
    while proc.poll() is None and not (
        pointer.is_file() and json.loads(pointer.read_text())["step"] > 0
    ):
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before its first timed checkpoint"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    at = json.loads(pointer.read_text())["step"]
    assert 0 < at < cfg.total_steps
    done = subprocess.run(
        _cli("--resume", str(run)), env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert f"continuing from the checkpoint at step {at}; the " in done.stderr
    assert json.loads((run / "summary.json").read_text())["steps"] == cfg.total_steps


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_stops_the_run_with_a_checkpoint(assets, tmp_path, sig) -> None:
    """Ctrl-C (or a scheduler's SIGTERM) reaches the trainer and its env worker (one process
    group); the run stops with a checkpoint at the step it was on, though none was due, and
    ``--resume`` goes on from it. SIGTERM kills the worker: the step under way is lost."""
    cfg = small_config(assets, total_steps=2400, checkpoint_seconds=1e6, vector="async")
    assert cfg.checkpoint_every > cfg.total_steps
    cmd, run, env = _cli_run(cfg, tmp_path)
    proc = subprocess.Popen(
        cmd, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.time() + 300
    while (
        proc.poll() is None
        and time.time() < deadline
        and not any(r["step"] >= 800 for r in MetricsLog.read(run / "metrics.jsonl"))
    ):
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[1]
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    at = json.loads((run / "checkpoints" / "latest.json").read_text())["step"]
    assert 800 <= at < cfg.total_steps
    assert f"stopped at step {at} of {cfg.total_steps}; the checkpoint there" in err
    assert f"dip-rl train --resume {run}" in err and "Traceback" not in err
    assert max(r["step"] for r in MetricsLog.read(run / "metrics.jsonl")) <= at
    assert not (run / "summary.json").exists()
    done = subprocess.run(
        _cli("--resume", str(run)), env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert f"from the checkpoint at step {at}; the 0 env steps" in done.stderr
    assert json.loads((run / "summary.json").read_text())["steps"] == cfg.total_steps


def test_resume_refuses_flags_that_would_change_the_run(tmp_path) -> None:
    done = subprocess.run(
        _cli("--resume", str(tmp_path), "--steps", "5", "--set", "seed=3"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert "continues that run with its own config.json, so --steps, --set cannot" in done.stderr


def test_a_whole_run_is_reproducible_across_processes_and_vector_modes(assets, tmp_path) -> None:
    """Same config and seed: the same losses, episodes and reward fits, whether the envs step in
    this process (sync) or in a worker process (async, the default), and in a fresh process."""
    cfg = small_config(assets, total_steps=800, vector="async")
    (tmp_path / "cfg.json").write_text(json.dumps({"config": cfg.model_dump(mode="json")}))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for name in ("a", "b"):
        done = subprocess.run(
            _cli("--config", str(tmp_path / "cfg.json"), "--run-dir", str(tmp_path / name)),
            env=env, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
    Trainer(cfg.model_copy(update={"vector": "sync"}), tmp_path / "sync", progress=False).train()
    runs = [_losses(tmp_path / name) for name in ("a", "b", "sync")]
    assert len(runs[0]) >= 10 and any("reward/train_acc" in r for r in runs[0])
    assert any("losses/qf" in r for r in runs[0])
    assert runs[0] == runs[1], "two processes, same seed"
    assert runs[0] == runs[2], "worker-process envs and in-process envs"


def _bulk_pairs(store: PreferenceStore) -> int:
    """Auto pairs of rounds' bulk draws (agent segments from replay, no clips)."""
    pairs = store.pairs()
    return sum(
        p.kind == "auto"
        and store.segment(p.right_id if p.demo_side == "left" else p.left_id).episode.startswith(
            "replay-"
        )
        for p in pairs
    )


def test_resume_after_kill(assets, tmp_path: Path) -> None:
    # step checkpoints only (a timed one could land between the checkpoint and the round the
    # test waits for, on a slow machine)
    cfg = small_config(
        assets, total_steps=2400, checkpoint_every=400, checkpoint_seconds=1e9, eval_episodes=1,
        vector="async",
    )  # fmt: skip
    cmd, run, env = _cli_run(cfg, tmp_path)
    proc = subprocess.Popen(
        cmd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    pointer = run / "checkpoints" / "latest.json"
    deadline = time.monotonic() + 600  # only so that a hung run fails; the wait is on the run

    def round_after_checkpoint() -> bool:  # kill between a checkpoint and the next one
        if not pointer.is_file() or json.loads(pointer.read_text())["step"] < 800:
            return False
        at = json.loads(pointer.read_text())["step"]
        rows = MetricsLog.read(run / "metrics.jsonl")
        return any("reward/round" in r and r["step"] > at for r in rows)

    while time.monotonic() < deadline and proc.poll() is None and not round_after_checkpoint():
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = json.loads(pointer.read_text())["step"]
    assert 800 <= killed_at < cfg.total_steps
    assert not (run / "summary.json").exists()
    with PreferenceStore.open(run / "store.sqlite") as st:
        made_before_kill = _bulk_pairs(st)
    rows = MetricsLog.read(run / "metrics.jsonl")
    rounds_at_checkpoint = sum("reward/round" in r and r["step"] <= killed_at for r in rows)
    # the killed run wrote rounds past its checkpoint: the resumed run must not keep them twice
    assert made_before_kill > rounds_at_checkpoint * cfg.dip.pairs_per_round
    done = subprocess.run(_cli("--resume", str(run)), env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "dip run finished" in done.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == cfg.total_steps
    rows = MetricsLog.read(run / "metrics.jsonl")
    steps = [r["step"] for r in rows]
    assert steps == sorted(steps)
    episodes = [r["episode/index"] for r in rows if "episode/index" in r]
    assert episodes == list(range(1, len(episodes) + 1))  # none lost, none duplicated
    rounds = [r["reward/round"] for r in rows if "reward/round" in r]
    assert rounds == list(range(1, len(rounds) + 1)) and len(rounds) >= 10
    # the store holds what an uninterrupted run writes: each round's pairs once
    with PreferenceStore.open(run / "store.sqlite") as st:
        assert _bulk_pairs(st) == len(rounds) * cfg.dip.pairs_per_round
        clips: dict[tuple[str, int], bytes] = {}
        for seg_id in st.segment_ids():
            seg = st.segment(seg_id)
            if seg.source == "agent" and seg.episode.startswith("agent-"):
                key = (seg.episode, seg.start)
                assert clips.setdefault(key, seg.embeddings.tobytes()) == seg.embeddings.tobytes()
        assert any(e.endswith(".r1") for e, _ in clips)  # the resumed attempt's own episodes
        assert st.integrity_check() == "ok"
    # resuming the finished run says so and changes nothing
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    again = subprocess.run(_cli("--resume", str(run)), env=env, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert "this run is finished; nothing to resume" in again.stdout
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_cli_rejects_bad_config(assets, tmp_path: Path) -> None:
    bad = subprocess.run(
        _cli("--set", "dip.segment_length=1", "--run-dir", str(tmp_path / "x")),
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "segment_length" in bad.stderr


@pytest.mark.parametrize("method", ["sqil", "dip"])
def test_short_run_beats_random_policy(assets, tmp_path: Path, method: str) -> None:
    """A short SQIL or DIP-RL run (no task reward: DIP-RL's comes from its own preference
    rounds) on the tiny untrained encoder already chops more than random play (on the paper's
    fixed world: a few thousand steps do not generalise across worlds)."""
    from dip_core.run.evaluate import evaluate

    cfg = small_config(
        assets,
        method=method,
        env=FIXED_ENV,
        demos=assets["demos_fixed"],
        total_steps=4000,
        num_envs=4,
        learning_starts=500,
        update_every=2,
        sac=SACConfig(batch_size=128, hidden=64),
    )
    if method == "dip":  # a reward model that can fit its pairs, refit every 500 steps
        cfg = cfg.model_copy(update={
            "reward": RewardConfig(hidden=64, max_iters=200, ensemble_size=2),
            "dip": DipConfig(first_round_at=500, reward_every=500, pairs_per_round=64, clip_pool=8),
        })  # fmt: skip
    trainer = Trainer(cfg, tmp_path / method, progress=False)
    trainer.train()

    class Uniform:
        def act(self, z, *, greedy, rng):
            return rng.integers(0, 6, len(z))

    kw = {"episodes": 16, "greedy": False, "seed": 3, "split": "train"}
    trained = evaluate(trainer.agent, trainer.encoder, cfg.env, **kw)
    uniform = evaluate(Uniform(), trainer.encoder, cfg.env, **kw)
    assert set(trained.world_seeds) == {FIXED_ENV.world_seed}
    assert trained.mean_return > uniform.mean_return + 0.5, (trained.returns, uniform.returns)


def test_demos_of_other_worlds_are_refused(assets, tmp_path: Path) -> None:
    from dip_core.data.demos import DatasetError

    fixed5 = TreeChopConfig(worlds="fixed", world_seed=5)
    cfg = small_config(assets, env=fixed5)
    with pytest.raises(DatasetError, match="env_config.worlds"):
        Trainer(cfg, tmp_path / "run", progress=False)
    cfg = small_config(assets, env=fixed5, demos=assets["demos_fixed"])
    with pytest.raises(DatasetError, match="env_config.world_seed"):
        Trainer(cfg, tmp_path / "run", progress=False)
    # a smaller pool than the demos were recorded for: some demo worlds are not training worlds
    cfg = small_config(assets, env=TEST_ENV.model_copy(update={"train_worlds": 1}))
    with pytest.raises(DatasetError, match=r"world_seed.*outside the training worlds"):
        Trainer(cfg, tmp_path / "run", progress=False)


def test_train_serves_the_labeler_from_the_training_process(assets, tmp_path: Path) -> None:
    cfg = small_config(assets, total_steps=3000, eval_episodes=0)
    (tmp_path / "cfg.json").write_text(json.dumps({"config": cfg.model_dump(mode="json")}))
    run = tmp_path / "run"
    args = ("--config", str(tmp_path / "cfg.json"), "--run-dir", str(run), "--labeler")
    proc = subprocess.Popen(
        _cli(*args, "--port", "0"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    url = None
    for line in proc.stdout:  # the server is up before training starts
        if line.startswith("labeler: http://127.0.0.1:"):
            url = line.split()[-1]
            break
    assert url is not None, proc.stderr.read()[-2000:]
    with urllib.request.urlopen(url, timeout=30) as page:  # served while the run trains
        assert page.status == 200 and b"<html" in page.read().lower()
    assert proc.poll() is None, "the request was answered by the training process"
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-2000:]
    assert "dip run finished" in out
    assert (run / "store.sqlite").is_file() and (run / "summary.json").is_file()
    with pytest.raises(OSError):  # the run's labeler ends with the run
        urllib.request.urlopen(url, timeout=5)
    bad = subprocess.run(_cli(*args, "--method", "sqil"), capture_output=True, text=True)
    assert (
        bad.returncode == 2
        and "--labeler needs a method that learns from preferences" in bad.stderr
    )


def test_a_run_on_a_postgresql_store_trains_into_it(assets, tmp_path: Path, pg_cluster) -> None:
    """`dip-rl train --store postgresql://...`: the pairs go to the database, and the run keeps
    the URL (without a password) for --resume."""
    from conftest import new_database

    url = new_database(pg_cluster, "train")
    cfg = small_config(assets)
    (tmp_path / "cfg.json").write_text(json.dumps({"config": cfg.model_dump(mode="json")}))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = tmp_path / "run"
    done = subprocess.run(
        _cli("--config", str(tmp_path / "cfg.json"), "--run-dir", str(run), "--store", url),
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert not (run / "store.sqlite").exists()
    assert (run / "store.url").read_text().strip() == url
    assert f"dip-rl label --store {url}" in done.stdout
    with PreferenceStore.open(url, create=False) as store:
        assert store.stats().pairs_by_kind.get("auto", 0) >= 2 * cfg.dip.pairs_per_round
        assert store.task() is not None
    pg_cluster.drop_database(url.rsplit("/", 1)[1])


def test_the_counts_diagnosis_sorts_every_step_of_a_run_by_wood_held(assets, tmp_path) -> None:
    run = tmp_path / "run"
    Trainer(small_config(assets), run, progress=False).train()
    done = subprocess.run(
        [sys.executable, "benchmarks/treechop_counts.py", str(run), "--episodes", "2",
         "--split", "train"],
        cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    groups = out["groups"]
    assert sum(g["steps"] for g in groups.values()) == round(out["mean_steps"] * 2)
    assert set(groups) <= {f"{side}-{n}" for side in ("tree", "free") for n in range(4)}
    for g in groups.values():
        assert abs(sum(g["action_share"].values()) - 1) < 0.01 and len(g["reward"]) == 6
