"""DIP-RL's reward rounds: infer demo ≻ agent preferences, store them, retrain the reward model.

At each round the trainer calls :meth:`PreferenceRounds.run`, which

1. samples demo and agent segments (embeddings and actions) and writes them to the store as
   auto-labelled pairs, demo preferred (the paper's inferred preferences);
2. adds a few pairs *with clips* that people can review in the labeler, and a few agent-vs-agent
   queries that only a person (or the simulated teacher) can answer;
3. retrains the reward model from the store's *effective* labels (newest human label, else auto),
   so labels given in the web UI since the last round are used;
4. sets review priorities: auto pairs the model doubts (it prefers the agent side, or the
   ensemble disagrees) go to people first.

The envs are idle while the model retrains (``dip.fit_threads`` torch threads). Retraining in a background thread while the loop went on with the previous
model, swapped in a fixed number of steps later, was tried: no faster on 2 cores (the fit then
competes with the learner for the cores) and it lowered DIP-RL's final evaluation over 12 seeded
40k-step runs (docs/speed.md).

The learner never reads the task reward here: agent clips carry ``task_return`` only as the
store's evaluation-only column (the teacher and diagnostics read it).
"""

from __future__ import annotations

import collections
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from dip_core.learner.replay import DemoBuffer, EmbeddingReplay
from dip_core.reward.diagnostics import (
    holdout_agent_segments,
    holdout_by_origin,
    holdout_mask,
    reward_diagnostics,
    spearman,
)
from dip_core.reward.model import PreferencePairs, RewardModel, train_reward
from dip_core.reward.schedule import (
    AUTO_SEGMENT_STEPS,
    auto_segment_length,
    queries_for_round,
)
from dip_core.reward.shortcuts import shortcut_metrics
from dip_core.run import metric_keys
from dip_core.run.config import TrainConfig
from dip_core.store import PreferenceData, PreferenceStore, SegmentIn

DIAGNOSTIC_HOLDOUT = 0.1
"""Share of demo episodes and replay ranges (a fixed hash of their names) never trained on: every
pair touching one is the diagnostics' held-out set."""
STOPPING_HOLDOUT = 0.1
"""Share of the other pairs (another fixed hash) kept for the fit's early stopping: the same
pairs every round, so a warm-started model is never scored on pairs it trained on before."""


@dataclasses.dataclass(frozen=True)
class AgentClip:
    """An agent segment kept with its frames (for people to look at)."""

    episode: str
    start: int
    emb: np.ndarray
    """Embeddings (L, D) float32."""
    act: np.ndarray
    """Actions (L,) int64."""
    frames: np.ndarray
    """Frames (L, H, W, 3) uint8: the observation each action was taken in."""
    task_return: float
    """Logs collected in the segment (evaluation only)."""

    def segment(self) -> SegmentIn:
        return SegmentIn(
            source="agent",
            episode=self.episode,
            start=self.start,
            embeddings=self.emb,
            actions=self.act,
            task_return=self.task_return,
            clip=self.frames,
        )


class PreferenceRounds:
    """Owns the clip pool and runs reward rounds against one store and one reward model."""

    def __init__(
        self,
        cfg: TrainConfig,
        store: PreferenceStore,
        model: RewardModel,
        demos: DemoBuffer,
        demo_frames: list[np.ndarray],
        rng: np.random.Generator,
    ) -> None:
        self.cfg = cfg
        self.store = store
        self.model = model
        self.demos = demos
        self.demo_frames = demo_frames
        self.rng = rng
        length = cfg.dip.segment_length
        if length != "auto":
            self.segment_length = int(length)
        elif demos is None:
            self.segment_length = AUTO_SEGMENT_STEPS
        else:
            self.segment_length = auto_segment_length(demos.episode_lengths)
        """Steps per segment (``dip.segment_length``, ``"auto"`` resolved on the demos)."""
        self.pool: collections.deque[AgentClip] = collections.deque(maxlen=cfg.dip.clip_pool)
        self.rounds = 0
        self.refits = 0
        """Fits between rounds (:meth:`refit`)."""
        self._probe: tuple[np.ndarray, np.ndarray] | None = None
        """Fixed probe segments (embeddings, actions) for the reward-drift metric."""
        self._probe_returns: np.ndarray | None = None
        self.fit_state: dict[str, torch.Tensor] | None = None
        """With ``dip.reward_ema``: the last fit's own parameters (the model holds the average
        the agent sees); checkpointed beside the model."""

    # ------------------------------------------------------------------ clip pool
    def add_episode(
        self,
        episode: str,
        emb: np.ndarray,
        act: np.ndarray,
        frames: np.ndarray,
        task_reward: np.ndarray,
    ) -> None:
        """Cut one random window of a finished agent episode into the clip pool."""
        length = self.segment_length
        if len(act) < length:
            return
        start = int(self.rng.integers(0, len(act) - length + 1))
        window = slice(start, start + length)
        self.pool.append(
            AgentClip(
                episode=episode,
                start=start,
                emb=np.ascontiguousarray(emb[window], np.float32),
                act=np.ascontiguousarray(act[window], np.int64),
                frames=np.ascontiguousarray(frames[window]),
                task_return=float(task_reward[window].sum()),
            )
        )

    def save_pool(self, path: Path) -> None:
        """Write the clip pool (a checkpoint keeps it: a resumed run can ask people at once)."""
        clips = list(self.pool)
        length = self.segment_length
        frame = self.demo_frames[0].shape[1:] if self.demo_frames else (0, 0, 3)
        np.savez_compressed(
            path,
            episode=np.array([c.episode for c in clips], dtype=str),
            start=np.array([c.start for c in clips], np.int64),
            emb=np.stack([c.emb for c in clips]) if clips else np.zeros((0, length, 0), np.float32),
            act=np.stack([c.act for c in clips]) if clips else np.zeros((0, length), np.int64),
            frames=np.stack([c.frames for c in clips])
            if clips
            else np.zeros((0, length, *frame), np.uint8),
            task_return=np.array([c.task_return for c in clips], np.float64),
        )

    def load_pool(self, path: Path) -> None:
        """Refill the clip pool from :meth:`save_pool`'s file."""
        with np.load(path, allow_pickle=False) as f:
            self.pool.clear()
            for i in range(len(f["start"])):
                self.pool.append(
                    AgentClip(
                        episode=str(f["episode"][i]),
                        start=int(f["start"][i]),
                        emb=f["emb"][i],
                        act=f["act"][i],
                        frames=f["frames"][i],
                        task_return=float(f["task_return"][i]),
                    )
                )

    # ------------------------------------------------------------------ segments
    def _demo_segments(self, n: int, with_clips: bool) -> list[SegmentIn]:
        length = self.segment_length
        emb, act, refs = self.demos.sample_segments(n, length, self.rng)
        task_return = self.demos.env_rewards(refs, length).sum(1)  # evaluation only
        slots = refs % self.demos.slots_per_env
        episodes = np.searchsorted(self.demos.episode_starts, slots, side="right") - 1
        segs = []
        for i in range(n):
            ep = int(episodes[i])
            start = int(slots[i] - self.demos.episode_starts[ep])
            clip = self.demo_frames[ep][start : start + length] if with_clips else None
            segs.append(
                SegmentIn(
                    source="demo",
                    episode=f"demo-{ep}",
                    start=start,
                    embeddings=emb[i],
                    actions=act[i],
                    task_return=float(task_return[i]),
                    clip=None if clip is None else np.ascontiguousarray(clip),
                )
            )
        return segs

    def _agent_segments(
        self, replay: EmbeddingReplay, n: int, steps: list[int] | None = None
    ) -> list[SegmentIn]:
        """``n`` agent segments: random windows, or (``steps``) windows starting at those steps
        of their episodes (``dip.pairing="same_step"``)."""
        length = self.segment_length
        refs = None if steps is None else self._same_step_refs(replay, steps, length)
        if refs is None:
            emb, act, refs = replay.sample_segments(n, length, self.rng)
        else:
            emb, act = replay.segments_at(refs, length)
        env, slot = np.divmod(refs, replay.slots_per_env)
        task_return = replay.env_rewards(refs, length).sum(1)  # evaluation only
        return [
            SegmentIn(
                source="agent",
                episode=f"replay-env{int(env[i])}",
                start=int(slot[i]),
                embeddings=emb[i],
                actions=act[i],
                task_return=float(task_return[i]),
            )
            for i in range(n)
        ]

    def _same_step_refs(
        self, replay: EmbeddingReplay, steps: list[int], length: int
    ) -> np.ndarray | None:
        """A stored window start per wanted episode step: a random one of those at that step,
        else of those at the nearest step stored; ``None`` when no window's step is known."""
        starts = replay.segment_starts(length)
        at = replay.episode_steps().reshape(-1)[starts]
        starts, at = starts[at >= 0], at[at >= 0]
        if starts.size == 0:
            return None
        order = np.argsort(at, kind="stable")
        starts, at = starts[order], at[order]
        values = np.unique(at)
        refs = np.empty(len(steps), np.int64)
        for i, step in enumerate(steps):
            nearest = values[np.argmin(np.abs(values - step))]
            lo, hi = np.searchsorted(at, nearest, "left"), np.searchsorted(at, nearest, "right")
            refs[i] = starts[self.rng.integers(lo, hi)]
        return refs

    # ------------------------------------------------------------------ a round
    def run(self, replay: EmbeddingReplay, step: int) -> dict[str, float]:
        """One reward round; returns its metrics (namespaced ``reward/...``)."""
        d = self.cfg.dip
        t0 = time.perf_counter()
        demo_segs = self._demo_segments(d.pairs_per_round, False)
        steps = [s.start for s in demo_segs] if d.pairing == "same_step" else None
        agent_segs = self._agent_segments(replay, d.pairs_per_round, steps)
        bulk = self.store.add_auto_pairs(
            demo_segs,
            agent_segs,
            priority=-1.0,  # no clips: never served to people first
        )
        # Before the refit, on segments it has not trained on (evaluation only: task returns).
        catch_up = self._catch_up(demo_segs, agent_segs)
        review = self._add_review_pairs()
        self._add_queries()
        data = self.store.preference_data(human_weight=d.human_weight)
        records = self.store.pairs(data.pair_ids)  # read once for the round's helpers
        held, stopping = self.fit_masks(data, records)
        # Scored before the refit, on pairs the model has not trained on yet.
        agent_preferred = self._agent_preferred(bulk)
        metrics = self._fit(data, records, held, stopping)
        self.rounds += 1
        metrics |= {"reward/round": self.rounds, "reward/agent_preferred": agent_preferred}
        metrics |= catch_up | self._drift(demo_segs, agent_segs)
        metrics |= self._human_accuracy(data)
        metrics |= self._diagnostics(data, held, records)
        metrics |= shortcut_metrics(
            data, held, n_actions=self.model.n_actions, state_dims=self.model.state_index,
            rng=np.random.default_rng([self.cfg.seed, self.rounds, 41]),  # not the run's stream
        )  # fmt: skip
        self._set_review_priorities(review)
        self._set_query_priorities()
        metrics["reward/segment_length"] = float(self.segment_length)
        metrics["reward/seconds"] = time.perf_counter() - t0
        return metrics

    def refit(self) -> dict[str, float]:
        """Retrain the reward model on the store as it is, between rounds (``dip.refit_answers``:
        new answers of people arrived); adds no pairs and does not count as a round. Returns
        the fit's metrics (``reward/refits`` counts these)."""
        t0 = time.perf_counter()
        data = self.store.preference_data(human_weight=self.cfg.dip.human_weight)
        records = self.store.pairs(data.pair_ids)
        held, stopping = self.fit_masks(data, records)
        metrics = self._fit(data, records, held, stopping)
        self.refits += 1
        self._set_query_priorities()
        return metrics | {"reward/refits": self.refits, "reward/seconds": time.perf_counter() - t0}

    def _fit(
        self, data: PreferenceData, records: list, held: np.ndarray, stopping: np.ndarray
    ) -> dict[str, float]:
        """Fit the reward model on ``data`` (less the ``held`` and ``stopping`` hold-outs);
        the fit's metrics."""
        d = self.cfg.dip
        threads = torch.get_num_threads()
        torch.set_num_threads(max(threads, d.fit_threads))
        targets, caught_up = self._auto_targets(data)
        prior, reviews = self.pu_prior(data, records)
        try:
            served = self._start_fit()
            pairs = dataclasses.replace(data, target=targets)  # no copy of the arrays
            report = train_reward(
                self.model, pairs, self.cfg.reward.model_copy(update={"pu_prior": prior}),
                self.rng, holdout=stopping, exclude=held, auto=data.label_source == "auto",
            )  # fmt: skip
            self._serve(served, data, ~held & ~stopping)
        finally:
            torch.set_num_threads(threads)
        answers = data.label_source != "auto"
        return {
            "reward/pairs": len(data.target),
            "reward/train_acc": report.train_accuracy,
            metric_keys.HOLDOUT_ACC: report.holdout_accuracy
            if report.holdout_accuracy is not None
            else float("nan"),
            "reward/iterations": report.iterations,
            "reward/fit_seconds": report.seconds,
            "reward/auto_ties": caught_up,
            "reward/pu_prior": prior,
            "reward/reviews": reviews,
            metric_keys.ANSWERS_TRAINED: int((answers & ~held & ~stopping).sum()),
            metric_keys.RETRAINED_AT: time.time(),
        }

    def pu_prior(self, data: PreferenceData, records: list) -> tuple[float, int]:
        """(The positive-unlabelled prior this round's fit uses, the reviews it counted): see
        ``DipConfig.prior_from_reviews``. A review is a demo-vs-agent pair whose effective label
        is a person's or the teacher's (a skip is no label)."""
        base, weight = self.cfg.reward.pu_prior, self.cfg.dip.prior_from_reviews
        answered = data.label_source != "auto"
        demo_side = np.array([r.demo_side or "" for r in records])
        reviewed = answered & (demo_side != "")
        n = int(reviewed.sum())
        if n == 0 or weight == 0:
            return base, n
        demo_better = np.where(demo_side[reviewed] == "left", data.target[reviewed] > 0.5,
                               data.target[reviewed] < 0.5)  # fmt: skip
        caught_up = float((~demo_better).sum())  # an "equal" counts: as good as the demo
        return min((weight * base + caught_up) / (weight + n), 0.95), n

    def fit_masks(self, data: PreferenceData, records: list) -> tuple[np.ndarray, np.ndarray]:
        """(diagnostics' hold-out, early stopping's hold-out) over ``data``'s pairs, neither ever
        trained on. Only auto labels are held out: every answer a person or the teacher gave
        trains (a tenth of them held out for a diagnostic was a tenth of a scarce budget lost)."""
        held = holdout_by_origin(self.store, data.pair_ids, DIAGNOSTIC_HOLDOUT, pairs=records)
        stopping = np.zeros_like(held)
        stopping[~held] = self._stopping_holdout(data.pair_ids[~held], records)
        people = data.label_source != "auto"
        return held & ~people, stopping & ~people

    def _stopping_holdout(self, pair_ids: np.ndarray, records: list | None = None) -> np.ndarray:
        """The fit's early-stopping hold-out over ``pair_ids`` (``dip.stopping_holdout``)."""
        if self.cfg.dip.stopping_holdout == "episodes":
            return holdout_by_origin(self.store, pair_ids, STOPPING_HOLDOUT, salt=1, pairs=records)
        return holdout_mask(pair_ids, STOPPING_HOLDOUT, salt=1)

    def _start_fit(self) -> dict[str, torch.Tensor] | None:
        """With ``dip.reward_ema``: put the fit's own last parameters into the model (it holds
        the averaged ones between rounds) and return the averaged ones."""
        if self.cfg.dip.reward_ema == 0 or self.fit_state is None:
            return None
        served = {k: v.clone() for k, v in self.model.state_dict().items()}
        self.model.load_state_dict(self.fit_state)
        return served

    def _serve(
        self, served: dict[str, torch.Tensor] | None, data: PreferencePairs, rows: np.ndarray
    ) -> None:
        """With ``dip.reward_ema``: keep the fit's parameters for the next fit and leave in the
        model their average with the previous round's, standardised on the transitions of the
        pairs the fit trained on (``rows``, a mask over ``data``)."""
        keep = self.cfg.dip.reward_ema
        if keep == 0:
            return
        self.fit_state = {k: v.clone() for k, v in self.model.state_dict().items()}
        if served is None:
            return
        blended = {
            k: keep * served[k] + (1 - keep) * v if v.is_floating_point() else v
            for k, v in self.fit_state.items()
        }
        self.model.load_state_dict(blended)
        if self.model.cfg.normalise:
            z = np.concatenate([data.left_emb[rows], data.right_emb[rows]])
            a = np.concatenate([data.left_act[rows], data.right_act[rows]]).reshape(-1)
            z = z.reshape(-1, self.model.emb_dim)
            self.model.fit_normaliser(
                torch.as_tensor(z, dtype=torch.float32), torch.as_tensor(a, dtype=torch.int64)
            )

    def _catch_up(self, demo: list[SegmentIn], agent: list[SegmentIn]) -> dict[str, float]:
        """``reward/logged_agent_minus_demo``: mean learned return of the round's new agent
        segments that collected a log minus that of its new demo segments, scored before the
        refit. Near or above 0, the agent's successes look like the demos to the model, and the
        "demo is better" auto labels push it to separate them on other cues. EVALUATION ONLY."""
        if self.rounds == 0:
            return {}
        logged = [s for s in agent if (s.task_return or 0) > 0]
        if not logged:
            return {"reward/logged_agent_segments": 0}

        def mean_return(segs: list[SegmentIn]) -> float:
            return float(self._segment_returns(*_stack(segs)).mean())

        return {
            "reward/logged_agent_minus_demo": mean_return(logged) - mean_return(demo),
            "reward/logged_agent_segments": len(logged),
        }

    def _drift(self, demo: list[SegmentIn], agent: list[SegmentIn]) -> dict[str, float]:
        """How much the refit moved the reward on a fixed probe set (the first round's first 64
        demo and 64 agent segments): ``reward/drift_spearman``, the rank correlation of the probe
        returns with last round's, and ``reward/drift``, the mean absolute change over their
        standard deviation."""
        if self._probe is None:
            self._probe = _stack(demo[:64] + agent[:64])
        now = self._segment_returns(*self._probe).numpy().astype(np.float64)
        before, self._probe_returns = self._probe_returns, now
        if before is None:
            return {}
        scale = max(float(before.std()), 1e-8)
        return {
            "reward/drift_spearman": spearman(before, now),
            "reward/drift": float(np.abs(now - before).mean() / scale),
        }

    def _auto_targets(self, data: PreferenceData) -> tuple[np.ndarray, float]:
        """Training targets: auto labels at ``dip.auto_confidence``, and (``dip.catch_up_ties``)
        as ties where the current model, before this refit, rates the agent side at or above
        the demo side. Returns the targets and the share of auto pairs trained as ties."""
        d = self.cfg.dip
        target = data.target.copy()
        auto = data.label_source == "auto"
        if not auto.any():
            return target, 0.0
        demo_left = target[auto] > 0.5
        conf = np.where(demo_left, d.auto_confidence, 1.0 - d.auto_confidence)
        tie = np.zeros(int(auto.sum()), bool)
        if d.catch_up_ties and self.rounds > 0:
            left = self._segment_returns(data.left_emb[auto], data.left_act[auto]).numpy()
            right = self._segment_returns(data.right_emb[auto], data.right_act[auto]).numpy()
            tie = np.where(demo_left, right >= left, left >= right)
        target[auto] = np.where(tie, 0.5, conf).astype(np.float32)
        return target, float(tie.mean())

    def _add_review_pairs(self) -> list[int]:
        n = min(self.cfg.dip.review_pairs_per_round, len(self.pool))
        if n == 0:
            return []
        picks = self.rng.choice(len(self.pool), size=n, replace=False)
        agents = [self.pool[int(i)].segment() for i in picks]
        sides = ["left" if x else "right" for x in self.rng.random(n) < 0.5]
        return self.store.add_auto_pairs(self._demo_segments(n, True), agents, demo_side=sides)

    def _add_queries(self) -> list[int]:
        supplied = 0
        if self.cfg.teacher is not None:  # what the teacher was given before this round
            reviews = self.cfg.dip.review_pairs_per_round if self.cfg.teacher.reviews else 0
            supplied = self.store.stats().pairs_by_kind.get("query", 0) + self.rounds * reviews
        n = min(queries_for_round(self.cfg, self.rounds, supplied), len(self.pool) // 2)
        if n == 0:
            return []
        picks = self.rng.choice(len(self.pool), size=2 * n, replace=False)
        ids = self.store.add_segments([self.pool[int(i)].segment() for i in picks])
        return self.store.add_pairs(list(zip(ids[0::2], ids[1::2], strict=True)), "query")

    def _pair_returns(self, pair_ids: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pair: learned return of the demo side, of the agent side, ensemble disagreement."""
        pairs = self.store.pairs(pair_ids)
        ids = sorted({s for p in pairs for s in (p.left_id, p.right_id)})
        segs = dict(zip(ids, self.store.segments(ids), strict=True))
        demo = [p.left_id if p.demo_side == "left" else p.right_id for p in pairs]
        agent = [p.right_id if p.demo_side == "left" else p.left_id for p in pairs]

        def stack(ids: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
            emb = torch.from_numpy(np.stack([segs[i].embeddings for i in ids]))
            act = torch.from_numpy(np.stack([segs[i].actions for i in ids]))
            return emb, act

        (de, da), (ae, aa) = stack(demo), stack(agent)
        with torch.no_grad():
            r_demo = self.model.segment_returns(de, da).numpy()
            r_agent = self.model.segment_returns(ae, aa).numpy()
            spread = self.model.disagreement(ae, aa, de, da).numpy()
        return r_demo, r_agent, spread

    def _agent_preferred(self, pair_ids: list[int]) -> float:
        sample = pair_ids[:64]
        r_demo, r_agent, _ = self._pair_returns(sample)
        return float(np.mean(r_agent > r_demo))

    def _set_review_priorities(self, pair_ids: list[int]) -> None:
        if not pair_ids:
            return
        r_demo, r_agent, spread = self._pair_returns(pair_ids)
        doubt = 1.0 / (1.0 + np.exp(-(r_agent - r_demo))) + spread
        self.store.set_priorities(pair_ids, doubt.tolist())

    def _human_accuracy(self, data) -> dict[str, float]:
        rows = np.flatnonzero(np.isin(data.label_source, ["human", "teacher"]))
        rows = rows[data.target[rows] != 0.5]
        if rows.size == 0:
            return {}
        with torch.no_grad():
            left = self.model.segment_returns(
                torch.from_numpy(data.left_emb[rows]), torch.from_numpy(data.left_act[rows])
            ).numpy()
            right = self.model.segment_returns(
                torch.from_numpy(data.right_emb[rows]), torch.from_numpy(data.right_act[rows])
            ).numpy()
        correct = (left > right) == (data.target[rows] > 0.5)
        return {
            metric_keys.ACC_HUMAN: float(correct.mean()),
            metric_keys.HUMAN_PAIRS: int(rows.size),
        }

    def _segment_returns(self, emb: np.ndarray, act: np.ndarray) -> torch.Tensor:
        with torch.no_grad():
            return self.model.segment_returns(torch.from_numpy(emb), torch.from_numpy(act))

    def _diagnostics(self, data: PreferenceData, held: np.ndarray, records) -> dict[str, float]:
        """Held-out diagnostics (pairs never trained on; agent segments' true task return).
        ``records``: the store's records of ``data``'s pairs, in order."""
        if not held.any():
            return {}
        held_ids, train_ids = data.pair_ids[held], data.pair_ids[~held]
        segments = holdout_agent_segments(self.store, held_ids, train_ids, pairs=records)
        sides = [p.demo_side for p in records]
        diag = reward_diagnostics(
            data, held, self._segment_returns, segments=segments, demo_side=sides
        )
        return diag.to_metrics()

    def _set_query_priorities(self) -> None:
        """Pending agent-vs-agent queries: the ones the ensemble disagrees on go first."""
        ids = self.store.answerable("teacher", kinds=("query",))  # anyone may still answer
        pending = self.store.pairs(ids) if ids else []
        if not pending:
            return
        left = self.store.segments([p.left_id for p in pending])
        right = self.store.segments([p.right_id for p in pending])

        def stack(segs, field):
            return torch.from_numpy(np.stack([getattr(s, field) for s in segs]))

        with torch.no_grad():
            score = self.model.disagreement(
                stack(left, "embeddings"), stack(left, "actions"),
                stack(right, "embeddings"), stack(right, "actions"),
            ).numpy()  # fmt: skip
        self.store.set_priorities([p.id for p in pending], score.tolist())


def _stack(segs: list[SegmentIn]) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings (N, L, D) float32 and actions (N, L) int64 of same-length segments."""
    emb = np.stack([s.embeddings for s in segs]).astype(np.float32)
    return emb, np.stack([s.actions for s in segs]).astype(np.int64)
