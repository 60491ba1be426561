"""The training harness: DIP-RL and the baselines (SQIL, SAC on the task reward, BC) in one loop.

Read top to bottom: set-up (encoder, demos, agent, buffers), the env loop (act, step, encode once,
store embeddings), SAC updates on mixed replay + demo batches relabelled by the method's reward
function (:mod:`dip_core.learner.mixing`), DIP-RL reward rounds (:mod:`dip_core.reward.preferences`), checkpoints.

Only the SAC baseline's reward function (``mixing.env_reward``), the simulated teacher and the
evaluation read the task reward. The replay keeps it beside each transition and the store keeps a
segment's task return in an evaluation-only column, but for ``dip`` and ``sqil`` nothing the
learner computes reads either: ``tests/test_trainer.py`` scrambles ``info["task_reward"]`` and
checks that the training trajectory does not change.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dip_core.data.demos import demo_score, open_run_demos
from dip_core.encoding.autoencoder import load_encoder
from dip_core.encoding.step_encoder import Visits, run_encoder
from dip_core.envs.vector import BatchStep, EnvBatch, EnvWorkerDied
from dip_core.learner.mixing import (
    refresh_rewards,
    relabel,
    rewards_of,
    sample_mixed,
    through_terminal,
)
from dip_core.learner.replay import DemoBuffer, EmbeddingReplay
from dip_core.learner.sac import DiscreteSAC
from dip_core.reward.model import RewardModel
from dip_core.reward.preferences import PreferenceRounds
from dip_core.reward.schedule import round_offset
from dip_core.reward.teacher import SimulatedTeacher
from dip_core.run import metric_keys
from dip_core.run.config import TrainConfig, save_config
from dip_core.run.devices import resolve as resolve_device
from dip_core.run.evaluate import EvalResult, evaluate
from dip_core.run.provenance import code_record
from dip_core.run.results import EVAL_KINDS, TrainResult, eval_key, worlds_record
from dip_core.run.runs import MetricsLog, RunDir
from dip_core.store import Segment

REFIT_MIN_STEPS = 500
"""Env steps between a reward fit and a refit for new answers (``dip.refit_answers``), and the
least distance to the next round at which a refit still runs."""

logger = logging.getLogger(__name__)


class TrainingStopped(Exception):
    """:meth:`Trainer.train` stopped on request before its last step, after a checkpoint."""

    def __init__(self, run_dir: Path, step: int, total: int) -> None:
        super().__init__(f"{run_dir}: stopped at step {step} of {total} (checkpoint written)")
        self.run_dir, self.step, self.total = run_dir, step, total


@dataclasses.dataclass
class _EpisodeTrace:
    """The current episode of one env (frames are kept only for DIP-RL's clip pool)."""

    emb: list[np.ndarray] = dataclasses.field(default_factory=list)
    act: list[int] = dataclasses.field(default_factory=list)
    frames: list[np.ndarray] = dataclasses.field(default_factory=list)
    task_reward: list[float] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class _StepDone:
    """A vector step waiting to be stored (the loop stores it while the envs take the next)."""

    z: np.ndarray
    """Embeddings the actions were taken on (N, D)."""
    actions: np.ndarray
    z_final: np.ndarray
    """Embeddings of the observations the actions led to (final ones where episodes ended)."""
    step: BatchStep


class Trainer:
    """One run of one method. ``Trainer(cfg, run_dir).train()``; ``resume=True`` continues."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, *, progress=True, store=None) -> None:
        self.cfg = cfg
        self.run = RunDir(run_dir, store=store)  # store: a postgresql:// URL, or the run's file
        self.progress = progress
        torch.set_num_threads(cfg.threads)
        self.rng = np.random.default_rng(cfg.seed)
        # E.g. TreeChop: every world a run may play, generated once and cached for every run.
        cfg.env.prepare(progress=progress)
        self.task = cfg.env.task()
        self.device = resolve_device(cfg.device)
        logger.info("%s on %s: computing on %s", cfg.method, self.task.env_id, self.device)
        frozen = load_encoder(self.run.encoder_of(cfg.encoder), device=self.device)
        self.encoder = run_encoder(frozen, cfg, len(self.task.action_names))
        self.agent = DiscreteSAC(
            self.encoder.latent_dim, len(self.task.action_names), cfg.sac, self.device,
            seed=cfg.seed,
        )  # fmt: skip
        self._episode_rewards: dict[str, np.ndarray] = {}
        """Per-step task rewards of demo and agent episodes by name. EVALUATION ONLY: read by
        a myopic simulated teacher, never by the learner."""
        self.demo_score: dict[str, float | int] | None = None
        """The demos' own score (:func:`dip_core.data.demos.demo_score`), for the summary."""
        self.demos, self.demo_frames = self._load_demos() if cfg.uses_demos else (None, [])
        # Room for every step plus one tail slot per episode end: nothing is overwritten.
        capacity = int(cfg.total_steps * 1.25) + 100 * cfg.num_envs
        self.replay = EmbeddingReplay(capacity, self.encoder.latent_dim, cfg.num_envs)
        self.reward_model: RewardModel | None = None
        self.rounds: PreferenceRounds | None = None
        self.teacher: SimulatedTeacher | None = None
        self.step = 0
        self._next_round = 0
        """Env step of the next reward round (DIP-RL)."""
        self.episode_returns: list[float] = []
        """Task metric of each finished training episode (evaluation only)."""
        self._update_metrics: list[dict[str, float]] = []
        self.attempt = 0
        """How many times this run was resumed (names this attempt's episodes)."""
        self._last_checkpoint = time.monotonic()
        self._stop = threading.Event()

    def request_stop(self) -> None:
        """Ask a running :meth:`train` to stop early: it finishes the env step under way, writes
        a checkpoint and raises :class:`TrainingStopped` (``--resume`` continues from there).
        Safe from a signal handler or another thread."""
        self._stop.set()

    def _last_step(self) -> int:
        return self.cfg.total_steps if self.cfg.algo.env_loop else self.cfg.bc_steps

    @property
    def steps_left(self) -> int:
        """Env steps (BC: gradient steps) still to train; 0 once only the evaluation is left."""
        return max(self._last_step() - self.step, 0)

    # ------------------------------------------------------------------ set-up
    def _load_demos(self) -> tuple[DemoBuffer, list[np.ndarray]]:
        ds = open_run_demos(self.cfg.demos, self.cfg.env)
        self.demo_score = demo_score(ds.manifest, self.task)
        embs, acts, frames, term = [], [], [], []
        for episode in ds:
            embs.append(self.encoder.encode_episode(episode.frames, episode.actions))
            acts.append(episode.actions)
            frames.append(episode.frames)
            term.append(episode.terminated and not self.cfg.bootstrap_terminal)
            self._episode_rewards[f"demo-{len(term) - 1}"] = episode.task_reward.astype(np.float32)
        # Demo task rewards ride along for evaluation and the teacher's reviews only (the
        # store's task_return column); no learner reads a buffer's env_reward of demos.
        rewards = [self._episode_rewards[f"demo-{i}"] for i in range(len(term))]
        return DemoBuffer.from_episodes(embs, acts, terminated=term, env_rewards=rewards), frames

    def _open_store(self) -> None:
        self.store = self.run.open_store(clip_cap_bytes=int(self.cfg.dip.clip_cap_mb * 2**20))
        self.store.set_task(self.task)  # what the labeler shows: action names, the question
        self.reward_model = RewardModel(
            self.encoder.latent_dim,
            len(self.task.action_names),
            self.cfg.reward,
            seed=self.cfg.seed,
            patch_grid=self.encoder.patch_grid,
        )
        assert self.demos is not None
        self.rounds = PreferenceRounds(
            self.cfg, self.store, self.reward_model, self.demos, self.demo_frames, self.rng
        )
        self._answers_at_fit = self.store.answer_count()  # a resumed run: those are in its fit
        self._last_fit_step = 0
        if self.cfg.teacher is not None:
            # Its own generator: the teacher's coin flips do not shift the learner's randomness.
            self.teacher = SimulatedTeacher(
                self.cfg.teacher,
                np.random.default_rng([self.cfg.seed, 7]),
                step_rewards=self._step_rewards,
            )

    # ------------------------------------------------------------------ main entry
    def train(self, *, resume: bool = False) -> TrainResult:
        t0 = time.time()
        if not resume and self.run.metrics.exists():
            raise FileExistsError(
                f"{self.run.root}: a run already exists here; pass --resume to continue it"
                " or choose another --run-dir"
            )
        if resume and self.run.summary.exists():
            raise FileExistsError(
                f"{self.run.root}: this run is finished (summary.json is written); nothing to "
                "resume. Read its summary.json, or start a new run with another --run-dir"
            )
        made = not self.run.root.exists()
        self.run.root.mkdir(parents=True, exist_ok=True)
        if self.cfg.algo.learns_reward:
            # First: a store this run may not open or write leaves no run folder behind.
            try:
                self._open_store()
            except BaseException:
                if made and not any(self.run.root.iterdir()):
                    self.run.root.rmdir()
                raise
        try:
            if not resume:
                save_config(self.cfg, self.run.root)
                self.run.keep_encoder(self.cfg.encoder)
            else:
                self._load_checkpoint()
        except BaseException:
            if self.cfg.algo.learns_reward:
                self.store.close()
            raise
        self.metrics = MetricsLog(self.run.metrics)
        try:
            if not self.cfg.algo.env_loop:
                self._train_bc()
            else:
                self._loop()
            self._checkpoint()
            if self._stop.is_set() and self.step < self._last_step():
                raise TrainingStopped(self.run.root, self.step, self._last_step())
            result = self._finish(time.time() - t0)
        finally:
            self.metrics.close()
            if self.cfg.algo.learns_reward:
                self.store.close()
        return result

    # ------------------------------------------------------------------ the env loop
    def _loop(self) -> None:
        cfg = self.cfg
        n = cfg.num_envs
        envs = EnvBatch(cfg.env, n, cfg.vector, workers=cfg.env_workers)
        try:
            self._run_envs(envs)
        finally:
            envs.close()

    def _run_envs(self, envs: EnvBatch) -> None:
        cfg, n = self.cfg, self.cfg.num_envs
        # A resumed run starts fresh episodes (env state is not checkpointed).
        obs = envs.reset(seed=cfg.seed * 1_000_003 + len(self.episode_returns))
        visits = [Visits() for _ in range(n)]  # each env's episode so far (``revisits``)
        z = self.encoder.encode(obs, visits)
        traces = [_EpisodeTrace(frames=[o]) for o in obs]
        recent: deque[float] = deque(self.episode_returns[-20:], maxlen=20)
        ep_return = np.zeros(n)
        bar = tqdm(
            total=cfg.total_steps, initial=self.step, unit="step", desc=cfg.method,
            disable=not self.progress,
        )  # fmt: skip
        self._next_round = self._next_round_step()
        done: _StepDone | None = None
        while self.step < cfg.total_steps and not self._stop.is_set():
            if done is not None and self._round_due():
                # Store the step (and run the round it brings) before the envs get busy again.
                self._record(done, traces, recent, ep_return, bar)
                done = None
            if self.step < cfg.learning_starts:
                actions = self.rng.integers(0, len(self.task.action_names), n)
            else:
                actions = self.agent.act(z, greedy=False, rng=self.rng)
            try:
                envs.step_async(actions)
                # While the worker steps the envs: store the previous step, then the SAC updates.
                if done is not None:
                    self._record(done, traces, recent, ep_return, bar)
                    done = None
                prev = self.step
                self._maybe_update(prev, prev + n)
                step = envs.step_wait()
            except EnvWorkerDied:
                # The SIGTERM that stops the run reached the worker too: every step so far is
                # stored (a step not yet recorded is, after the loop); the one under way is lost.
                if self._stop.is_set():
                    break
                raise
            z_final = self.encoder.encode_next(step.next_obs, z, actions, visits)
            z_next = z_final.copy()
            ended = np.flatnonzero(step.ended)
            if ended.size:
                for i in ended:
                    visits[i] = Visits()
                z_next[ended] = self.encoder.encode(step.obs[ended], [visits[i] for i in ended])
            done = _StepDone(z, actions, z_final, step)
            z = z_next
            self.step += n
        if done is not None:
            self._record(done, traces, recent, ep_return, bar)
        self._flush_updates()
        bar.close()

    def _record(
        self, done: _StepDone, traces: list[_EpisodeTrace], recent, ep_return: np.ndarray, bar
    ) -> None:
        """Store a finished step (replay, episode traces) and run what falls due at its step
        count: a reward round, the teacher, a checkpoint. ``self.step`` already counts it."""
        cfg, step, n = self.cfg, done.step, self.cfg.num_envs
        z, actions = done.z, done.actions
        self.replay.add(
            z, actions, done.z_final, step.terminated, step.truncated,
            env_reward=step.task_reward, model_reward=self._model_rewards(z, actions),
            died=step.died,
        )  # fmt: skip
        ep_return += step.task_reward
        for i in range(n):
            tr = traces[i]
            tr.emb.append(z[i])
            tr.act.append(int(actions[i]))
            tr.task_reward.append(float(step.task_reward[i]))
            if self.rounds is not None:
                tr.frames.append(step.next_obs[i])
        if step.ended.any():
            for i in np.flatnonzero(step.ended):
                self._end_episode(traces[i], done.z_final[i], float(ep_return[i]), recent)
                traces[i] = _EpisodeTrace(frames=[step.obs[i]])
                ep_return[i] = 0.0
            bar.set_postfix(
                {self.task.metric: f"{np.mean(recent):.2f}", "eps": len(self.episode_returns)},
                refresh=False,
            )
        bar.update(n)
        prev = self.step - n
        if self._round_due():
            self._reward_round()
            self._next_round = self._next_round_step()
            if self._next_round >= cfg.total_steps:  # people: later answers wait for a next run
                self.metrics.write(self.step, {metric_keys.RUN_PHASE: "last_round_done"})
        if self.teacher is not None and self.step // cfg.teacher_every > prev // cfg.teacher_every:
            answered = self.teacher.maybe_label(self.store, self.step)
            if answered:
                self.metrics.write(self.step, {"teacher/labels": len(answered)})
        if self.step // REFIT_MIN_STEPS > prev // REFIT_MIN_STEPS and self._refit_due():
            self._reward_round(refit=True)
        due_by_time = time.monotonic() - self._last_checkpoint >= cfg.checkpoint_seconds
        if self.step // cfg.checkpoint_every > prev // cfg.checkpoint_every or due_by_time:
            self._checkpoint()

    def _next_round_step(self) -> int:
        d = self.cfg.dip
        done = self.rounds.rounds if self.rounds is not None else 0
        return d.first_round_at + round_offset(done, d.reward_every, d.reward_every_growth)

    def _round_due(self) -> bool:
        return self.rounds is not None and self.step >= self._next_round

    def _refit_due(self) -> bool:
        """``dip.refit_answers`` new answers since the last fit, which was at least
        ``REFIT_MIN_STEPS`` ago, and no round within ``REFIT_MIN_STEPS``."""
        need = self.cfg.dip.refit_answers
        if need == 0 or self.rounds is None or self.rounds.rounds == 0:
            return False
        if self.step - self._last_fit_step < REFIT_MIN_STEPS:
            return False
        if self._next_round - self.step < REFIT_MIN_STEPS:
            return False  # the round brings them in soon enough
        return self.store.answer_count() - self._answers_at_fit >= need

    def _reward_round(self, *, refit: bool = False) -> None:
        """Retrain the reward model (a round of preferences.py, or with ``refit`` a fit on the
        store as it is) and relabel every stored transition with it."""
        assert self.rounds is not None
        answers = self.store.answer_count()  # before the fit: a later answer waits for the next
        metrics = self.rounds.refit() if refit else self.rounds.run(self.replay, self.step)
        self._answers_at_fit = answers
        self._last_fit_step = self.step
        self._refresh_rewards()
        self.metrics.write(self.step, metrics)

    def _refresh_rewards(self) -> None:
        assert self.reward_model is not None and self.demos is not None
        refresh_rewards(self.replay, self.reward_model)
        refresh_rewards(self.demos, self.reward_model)
        self.agent.reset_value_range()  # the rewards it saw are gone

    def _model_rewards(self, z: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """The current reward model's rewards of new transitions (DIP-RL, once it has one)."""
        if self.rounds is None or self.rounds.rounds == 0:
            return None
        assert self.reward_model is not None
        return rewards_of(self.reward_model, z, actions)

    def _end_episode(self, tr: _EpisodeTrace, z_last: np.ndarray, ret: float, recent) -> None:
        self.episode_returns.append(ret)
        recent.append(ret)
        self.metrics.write(
            self.step,
            {
                metric_keys.episode_key(self.task.metric): ret,
                "episode/length": len(tr.act),
                "episode/index": len(self.episode_returns),
            },
        )
        if self.rounds is not None:
            name = self._episode_name(len(self.episode_returns) - 1)
            task_reward = np.asarray(tr.task_reward, np.float32)
            if self.teacher is not None:  # only a simulated teacher reads them
                self._episode_rewards[name] = task_reward
            self.rounds.add_episode(
                name, np.stack([*tr.emb, z_last]), np.asarray(tr.act, np.int64),
                np.stack(tr.frames), task_reward,
            )  # fmt: skip

    def _step_rewards(self, seg: Segment) -> np.ndarray:
        """Per-step task rewards (L,) of a stored segment, for a myopic teacher (evaluation
        only): demo and agent-episode segments by name, bulk replay segments from the replay."""
        if seg.episode.startswith("replay-env"):
            env = int(seg.episode.removeprefix("replay-env"))
            ref = env * self.replay.slots_per_env + seg.start
            return self.replay.env_rewards(np.array([ref]), seg.length)[0]
        window = np.arange(seg.start, seg.start + seg.length)
        rewards = self._episode_rewards.get(seg.episode)
        if rewards is None or window[-1] >= len(rewards):
            raise KeyError(f"no per-step task rewards for segment {seg.id} ({seg.episode})")
        return rewards[window]

    def _episode_name(self, index: int) -> str:
        """``agent-<index>``, with ``.r<k>`` after the k-th resume: episodes a killed run played
        past its checkpoint keep their names in the store, and a resumed run plays others."""
        return f"agent-{index}" if self.attempt == 0 else f"agent-{index}.r{self.attempt}"

    def _maybe_update(self, prev_step: int, new_step: int) -> None:
        """The SAC updates due as the step count goes from ``prev_step`` to ``new_step``."""
        cfg = self.cfg
        if new_step <= cfg.learning_starts:
            return
        start = max(prev_step, cfg.learning_starts)
        updates = new_step // cfg.update_every - start // cfg.update_every
        reward_fn = cfg.algo.reward
        assert reward_fn is not None, f"{cfg.method} makes no SAC updates"
        frac = cfg.effective_demo_fraction
        for _ in range(updates):
            mixed = sample_mixed(self.replay, self.demos, cfg.sac.batch_size, frac, self.rng)
            batch = relabel(mixed, reward_fn, self.device)
            if cfg.bootstrap_terminal and cfg.algo.imitation:
                batch = through_terminal(batch, cfg.death, cfg.sac.gamma)
            self._update_metrics.append(self.agent.update(batch))
        if len(self._update_metrics) >= 100:
            self._flush_updates()

    def _flush_updates(self) -> None:
        """Log the mean of the update metrics gathered since the last flush."""
        if not self._update_metrics:
            return
        keys = self._update_metrics[0].keys()
        mean = {k: float(np.mean([m[k] for m in self._update_metrics])) for k in keys}
        self.metrics.write(self.step, mean | {"charts/updates": self.agent.updates})
        self._update_metrics = []

    # ------------------------------------------------------------------ BC
    def _train_bc(self) -> None:
        assert self.demos is not None
        cfg = self.cfg
        for it in tqdm(range(self.step, cfg.bc_steps), desc="bc", disable=not self.progress):
            if self._stop.is_set():
                self.step = it
                return
            b = self.demos.sample(cfg.sac.batch_size, self.rng)
            z, a = torch.from_numpy(b.z).to(self.device), torch.from_numpy(b.a).to(self.device)
            m = self.agent.bc_update(z, a)
            if (it + 1) % 500 == 0:
                self.metrics.write(it + 1, m)
        self.step = cfg.bc_steps

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint(self) -> None:
        self._last_checkpoint = time.monotonic()
        self._flush_updates()
        partial = self.run.new_checkpoint(self.step)
        torch.save(self.agent.state_dict(), partial / "agent.pt")
        if self.reward_model is not None:
            torch.save(self.reward_model.state_dict(), partial / "reward.pt")
        if self.rounds is not None and self.rounds.fit_state is not None:
            torch.save(self.rounds.fit_state, partial / "reward_fit.pt")
        self.replay.save(partial / "replay.npz")
        state = {
            "step": self.step,
            "episode_returns": self.episode_returns,
            "rng": self.rng.bit_generator.state,
            "rounds": self.rounds.rounds if self.rounds is not None else 0,
        }
        if self.rounds is not None:
            state["store_marks"] = self.store.marks()
            self.rounds.save_pool(partial / "clip_pool.npz")
        if self.teacher is not None:
            agent = {k: v for k, v in self._episode_rewards.items() if k.startswith("agent-")}
            np.savez_compressed(partial / "episode_rewards.npz", **agent)
        (partial / "state.json").write_text(json.dumps(state))
        self.run.commit_checkpoint(partial, self.step)

    def _load_checkpoint(self) -> None:
        ckpt = self.run.latest_checkpoint()
        state = None if ckpt is None else json.loads((ckpt / "state.json").read_text())
        if self.rounds is not None:
            self._rewind_store({} if state is None else state.get("store_marks", {}))
        logged = max((r.get("step", 0) for r in MetricsLog.read(self.run.metrics)), default=0)
        at = 0 if state is None else int(state["step"])
        logger.info(
            "resume %s: continuing from %s; the %d env steps taken after it are run again",
            self.run.root,
            f"the checkpoint at step {at}" if state is not None else "step 0 (no checkpoint)",
            max(0, logged - at),
        )
        if ckpt is None:
            MetricsLog.truncate_after(self.run.metrics, 0)
            return
        where = self.device
        self.agent.load_state_dict(
            torch.load(ckpt / "agent.pt", map_location=where, weights_only=True)
        )
        if self.reward_model is not None:
            saved = torch.load(ckpt / "reward.pt", map_location="cpu", weights_only=True)
            self.reward_model.load_state_dict(saved)
        self.replay = EmbeddingReplay.load(ckpt / "replay.npz")
        self.step = int(state["step"])
        # Checkpoints written before other envs existed call them episode_logs.
        saved = state.get("episode_returns", state.get("episode_logs", []))
        self.episode_returns = [float(x) for x in saved]
        self.rng.bit_generator.state = state["rng"]
        if self.rounds is not None:
            self.rounds.rounds = int(state["rounds"])
            if (ckpt / "reward_fit.pt").is_file():
                fit = torch.load(ckpt / "reward_fit.pt", map_location="cpu", weights_only=True)
                self.rounds.fit_state = fit
            if (ckpt / "clip_pool.npz").is_file():
                self.rounds.load_pool(ckpt / "clip_pool.npz")
            if (ckpt / "episode_rewards.npz").is_file():
                with np.load(ckpt / "episode_rewards.npz", allow_pickle=False) as f:
                    self._episode_rewards.update({k: f[k] for k in f.files})
            if self.rounds.rounds:
                self._refresh_rewards()  # derived data: not in the checkpoint
        MetricsLog.truncate_after(self.run.metrics, self.step)

    def _rewind_store(self, marks: dict[str, int]) -> None:
        """Undo the killed run's store writes after the checkpoint (its rounds run again), and
        name this attempt's episodes apart from the killed run's."""
        marks = {table: int(marks.get(table, 0)) for table in ("segments", "pairs", "labels")}
        removed, kept = self.store.rewind(marks)
        self.attempt = self.store.bump_counter("trainer_resumes")
        if removed or kept:
            logger.info(
                "resume: removed %d pairs the killed run made after its last checkpoint (they "
                "are made again); kept %d that people labelled",
                removed,
                kept,
            )

    # ------------------------------------------------------------------ the end
    def _finish(self, seconds: float) -> TrainResult:
        cfg = self.cfg
        self.metrics.write(self.step, {metric_keys.RUN_PHASE: "evaluating"})
        evals: dict[str, EvalResult] = {}
        for split, greedy in EVAL_KINDS:
            episodes = cfg.episodes_for(split)
            if episodes:
                evals[eval_key(split, greedy)] = evaluate(
                    self.agent, self.encoder, cfg.env, episodes=episodes, greedy=greedy,
                    seed=cfg.seed + 7, split=split,
                )  # fmt: skip
        returns = self.episode_returns
        result = TrainResult(
            run_dir=self.run.root,
            task=self.task,
            episodes=len(returns),
            mean_return=float(np.mean(returns)) if returns else 0.0,
            max_return=max(returns) if returns else 0.0,
            evals=evals,
            worlds=worlds_record(cfg.env),
            seconds=seconds,
            demos=self.demo_score,
        )
        summary = result.summary() | {
            "method": cfg.method,
            "steps": self.step,
            "code": code_record(),
        }
        self.run.write_summary(summary)
        m = self.task.metric
        for key, ev in evals.items():
            name = key.removeprefix("eval_")
            self.metrics.write(
                self.step,
                {f"eval/{name}_mean_{m}": ev.mean_return, f"eval/{name}_max": ev.max_return},
            )
        self.metrics.write(self.step, {metric_keys.RUN_PHASE: "finished"})
        return result
