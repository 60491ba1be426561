"""A simulated teacher: a scripted label source that answers pending queries from the task reward.

One more label source (``source="teacher"`` in the store, labeler id ``teacher-<name>``) beside
the auto-labeler and the people in the web UI; the trainer calls :meth:`SimulatedTeacher.maybe_label`
every so often and does not know whether people or a teacher fill the queue. Besides the SAC
baseline and evaluation, it is the only component that reads task rewards
(:attr:`~dip_core.store.records.Segment.task_return`).

Noise models (Lee et al. 2021, "B-Pref", Sec. 3; their ``get_label``), applied in this order:

1. **skip**: if both segment returns are ``<= skip_threshold``, answer ``"skip"``.
2. **equal**: if ``|R_left - R_right| <= equal_threshold``, answer ``"equal"`` (B-Pref: strict
   ``<``; with ``<=`` a threshold of 0 marks exact ties equal, useful for integer log counts).
3. **myopia**: the compared returns are ``sum_t gamma^(L-1-t) r_t`` (the last step has weight 1,
   earlier steps less); ``gamma < 1`` needs per-step rewards (see ``step_rewards``).
4. **Boltzmann rationality**: ``P(left) = sigmoid(beta * (R_left - R_right))`` on those returns;
   ``beta = inf`` is deterministic, with a fair coin on exact ties (the limit of the sigmoid; B-Pref's
   oracle picks the first segment on ties, a position bias).
5. **mistake**: the left/right answer is flipped with probability ``mistake``.

Thresholds are absolute, in task-return units. B-Pref sets them relative to the mean return of a
segment (``eps * mean episode return * L / T``); on TreeChop (+1 per log, a 20-step segment
usually holds 0 logs) any B-Pref threshold below one log only separates exact ties, hence the
presets' values.

How the teacher picks pairs
    It answers the pairs the web UI's queue serves as pending (``query``/``added`` pairs that no
    person answered), never ``auto`` pairs (task reward cannot judge a demo that has not reached a
    tree yet), and never a pair with a live (not undone) human label, skips included. It does not
    lease through ``next_query``: that serves pairs in one fixed order (priority, then age), so it
    cannot take pairs at random, and it serves a pair a person skipped again after every release, so
    a teacher that must not answer it would stall on it. Instead it lists the pending pairs
    (:func:`answerable_pairs`), orders them with :func:`choose` and labels each with
    ``submit_label(..., require_lease=False)``; the store refuses a pair leased to someone else (a
    person looking at it), and the teacher moves on to the next.

Active selection (PEBBLE, Lee et al. 2021)
    ``selection="uniform"`` takes pending pairs at random. ``"disagreement"`` takes those with the
    highest score first: the ``scores`` passed to ``maybe_label`` if given, else the pairs' store
    priority. The trainer feeds it after each reward refit::

        pending = answerable_pairs(store, teacher.labeler_id)
        left = store.segments([p.left_id for p in pending])
        right = store.segments([p.right_id for p in pending])
        score = model.disagreement(
            np.stack([s.embeddings for s in left]), np.stack([s.actions for s in left]),
            np.stack([s.embeddings for s in right]), np.stack([s.actions for s in right]),
        ).numpy()
        store.set_priorities([p.id for p in pending], score)  # people see them first too

    and, when it creates queries, can draw a large candidate pool of agent-vs-agent pairs and keep
    ``choose(candidates, scores, rng, selection="disagreement", k=queries_per_round)`` (PEBBLE's
    disagreement sampling).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
import pydantic

if TYPE_CHECKING:  # the run config imports TeacherConfig: keep SQLite out of it
    from dip_core.store import PairRecord, PreferenceStore, Segment

logger = logging.getLogger(__name__)

Selection = Literal["uniform", "disagreement"]
StepRewards = Callable[["Segment"], np.ndarray]
"""Per-step task rewards of a stored segment, shape (L,), float (e.g. looked up by episode and
start in the trainer's rollout log). Only needed for a myopic teacher (``gamma < 1``)."""

PENDING_KINDS = ("query", "added")


class TeacherConfig(pydantic.BaseModel):
    """Settings of a simulated (scripted) teacher; see the module docstring for the noise models."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")

    name: str = pydantic.Field("oracle", min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    """Teacher name; its labeler id in the store is ``teacher-<name>``."""
    beta: float = pydantic.Field(math.inf, gt=0)
    """Boltzmann rationality: ``P(left) = sigmoid(beta * (R_left - R_right))``; ``inf``: always the
    better segment (a coin on exact ties)."""
    gamma: float = pydantic.Field(1.0, gt=0, le=1)
    """Myopic discount within a segment: step ``t`` of ``L`` weighs ``gamma^(L-1-t)``; ``< 1``
    needs per-step rewards."""
    mistake: float = pydantic.Field(0.0, ge=0, le=1)
    """Probability of flipping a left/right answer."""
    equal_threshold: float | None = pydantic.Field(None, ge=0)
    """Answer ``"equal"`` when ``|R_left - R_right| <= equal_threshold``; ``None``: never."""
    skip_threshold: float | None = None
    """Answer ``"skip"`` when both returns are ``<= skip_threshold``; ``None``: never."""
    labels_per_1000_steps: float = pydantic.Field(10.0, ge=0)
    """Answers (skips included) allowed per 1000 env steps, cumulative from step 0."""
    budget: int = pydantic.Field(1000, ge=0)
    """Total answers over the run (skips count: B-Pref counts queries asked)."""
    selection: Selection = "uniform"
    """``"uniform"``: pending pairs at random; ``"disagreement"``: highest score first (PEBBLE)."""
    reviews: bool = False
    """Also review demo-vs-agent auto pairs, as a person may (highest review priority first with
    ``"disagreement"``: the pairs where the model doubts the demo is better). Off: agent-vs-agent
    queries only (B-Pref's setting)."""

    @property
    def labeler_id(self) -> str:
        """The labeler id under which the teacher's labels are stored."""
        return f"teacher-{self.name}"


PRESETS: dict[str, dict[str, object]] = {
    "oracle": {"equal_threshold": 0.0},
    "coin": {},
    "noisy": {"mistake": 0.1, "equal_threshold": 0.0},
    "mistake": {"mistake": 0.1, "equal_threshold": 0.0},
    "stoch": {"beta": 1.0},
    "myopic": {"gamma": 0.9},
    "equal": {"equal_threshold": 0.0},
    "skip": {"skip_threshold": 0.0},
}
"""B-Pref's scripted teachers (``noisy`` is the brief's name for B-Pref's "Mistake" teacher; the
B-Pref README calls the ``beta = 1`` teacher "Noisy"; here that one is ``stoch``). The ``oracle``
and the ``noisy`` teacher answer an exact tie "equal", as a person who sees two clips collect the
same logs would: most agent-vs-agent windows on TreeChop tie, and a coin flip there is a wrong
label half the time (``coin`` is the oracle that flips one, B-Pref's setting up to its position
bias; ``equal`` is kept as a name for the oracle). ``skip`` skips pairs where neither segment
gains reward (see the thresholds note in the module docstring)."""


def make_teacher(name: str, **overrides: object) -> TeacherConfig:
    """The preset teacher ``name`` (see :data:`PRESETS`), with optional field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown teacher preset {name!r}; choose one of {sorted(PRESETS)}")
    return TeacherConfig(**{"name": name, **PRESETS[name], **overrides})


# ----------------------------------------------------------------------------- labelling rules


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """Myopic returns ``sum_t gamma^(L-1-t) r_t`` of per-step rewards (N, L): shape (N,)."""
    rewards = np.asarray(rewards, dtype=np.float64)
    weights = gamma ** np.arange(rewards.shape[-1] - 1, -1, -1, dtype=np.float64)
    return rewards @ weights


def preference_probability(diff: np.ndarray, beta: float) -> np.ndarray:
    """``P(left) = sigmoid(beta * diff)``; for ``beta = inf`` 1, 0, or 0.5 on exact ties."""
    diff = np.asarray(diff, dtype=np.float64)
    if math.isinf(beta):
        return np.where(diff > 0, 1.0, np.where(diff < 0, 0.0, 0.5))
    return 0.5 * (1.0 + np.tanh(0.5 * beta * diff))  # a sigmoid that cannot overflow


def scripted_labels(
    cfg: TeacherConfig, left: np.ndarray, right: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """The teacher's answers for N pairs: array (N,) of ``"left" | "right" | "equal" | "skip"``.

    ``left``/``right`` are per-step task rewards (N, L), or segment returns (N,) when
    ``cfg.gamma == 1``.
    """
    left, right = np.asarray(left, dtype=np.float64), np.asarray(right, dtype=np.float64)
    if left.shape != right.shape or left.ndim not in (1, 2):
        raise ValueError(
            f"scripted_labels: left and right must both have shape (N,) or (N, L), got "
            f"{left.shape} and {right.shape}"
        )
    if left.ndim == 1 and cfg.gamma < 1:
        raise ValueError(
            f"teacher {cfg.name!r}: gamma={cfg.gamma} (myopic) needs per-step rewards (N, L), "
            "got segment returns (N,)"
        )
    ret_left = left.sum(-1) if left.ndim == 2 else left
    ret_right = right.sum(-1) if right.ndim == 2 else right
    if left.ndim == 2 and cfg.gamma < 1:
        diff = discounted_returns(left, cfg.gamma) - discounted_returns(right, cfg.gamma)
    else:
        diff = ret_left - ret_right
    p_left = preference_probability(diff, cfg.beta)
    chose_left = rng.random(p_left.shape) < p_left
    flipped = rng.random(p_left.shape) < cfg.mistake
    labels = np.where(chose_left != flipped, "left", "right").astype("<U5")
    if cfg.equal_threshold is not None:
        labels[np.abs(ret_left - ret_right) <= cfg.equal_threshold] = "equal"
    if cfg.skip_threshold is not None:
        labels[np.maximum(ret_left, ret_right) <= cfg.skip_threshold] = "skip"
    return labels


def choose(
    candidates: Sequence[int] | np.ndarray,
    scores: Sequence[float] | np.ndarray | None,
    rng: np.random.Generator,
    *,
    selection: Selection = "uniform",
    k: int | None = None,
) -> np.ndarray:
    """Order candidates (e.g. pair ids) for labelling and keep the first ``k`` (all by default).

    ``"uniform"``: a random permutation (``scores`` ignored). ``"disagreement"``: descending
    ``scores`` (one per candidate, e.g. ensemble disagreement), ties in random order.
    """
    candidates = np.asarray(candidates)
    n = candidates.shape[0]
    if selection == "uniform":
        order = rng.permutation(n)
    elif selection == "disagreement":
        if scores is None or len(scores) != n:
            raise ValueError(
                f"choose: selection 'disagreement' needs one score per candidate ({n}), got "
                f"{None if scores is None else len(scores)}"
            )
        score = np.asarray(scores, dtype=np.float64)
        order = np.lexsort((rng.random(n), -np.nan_to_num(score, nan=-np.inf)))
    else:
        raise ValueError(
            f"choose: selection must be 'uniform' or 'disagreement', got {selection!r}"
        )
    return candidates[order[:k] if k is not None else order]


# ----------------------------------------------------------------------------- store side


def answerable_pairs(
    store: PreferenceStore, labeler_id: str, kinds: Sequence[str] = PENDING_KINDS
) -> list[PairRecord]:
    """Pending pairs of ``kinds`` (agent-vs-agent by default) ``labeler_id`` may answer now: the
    queue's own rule (``PreferenceStore.answerable``), so a teacher and a person are never both
    given a pair."""
    ids = store.answerable(labeler_id, kinds=tuple(kinds))
    return store.pairs(ids) if ids else []


class SimulatedTeacher:
    """Answers pending queries from the task reward at a fixed rate (see the module docstring).

    Example::

        teacher = SimulatedTeacher(make_teacher("noisy"), np.random.default_rng(seed))
        label_ids = teacher.maybe_label(store, env_step)  # every few hundred env steps
    """

    def __init__(
        self,
        cfg: TeacherConfig,
        rng: np.random.Generator,
        *,
        step_rewards: StepRewards | None = None,
    ) -> None:
        if cfg.gamma < 1 and step_rewards is None:
            raise ValueError(
                f"teacher {cfg.name!r}: gamma={cfg.gamma} (myopic) needs per-step task rewards; "
                "pass step_rewards=<segment -> rewards (L,)>, or use gamma=1"
            )
        self.cfg = cfg
        self._rng = rng
        self._step_rewards = step_rewards
        self._answered: int | None = None

    @property
    def labeler_id(self) -> str:
        """``teacher-<name>``."""
        return self.cfg.labeler_id

    def answered(self, store: PreferenceStore) -> int:
        """Answers given so far, counted once from the store (a resumed run keeps its budget)."""
        if self._answered is None:
            self._answered = sum(
                r.kind == "label" and r.labeler == self.labeler_id
                for history in store.histories().values()
                for r in history
            )
        return self._answered

    def allowance(self, store: PreferenceStore, env_step: int) -> int:
        """How many answers the rate and the budget allow now."""
        allowed = math.floor(env_step * self.cfg.labels_per_1000_steps / 1000 + 1e-9)
        return max(0, min(self.cfg.budget, allowed) - self.answered(store))

    def maybe_label(
        self,
        store: PreferenceStore,
        env_step: int,
        *,
        scores: Mapping[int, float] | None = None,
    ) -> list[int]:
        """Answer as many pending pairs as the rate allows at ``env_step``; return the label ids.

        ``scores`` (pair id -> disagreement) orders pairs for ``selection="disagreement"``; without
        it the pairs' store priorities are used. Fewer answers are given when fewer pairs are
        pending; the rest of the allowance carries over to later calls.
        """
        allowance = self.allowance(store, env_step)
        if allowance == 0:
            return []
        kinds = (*PENDING_KINDS, "auto") if self.cfg.reviews else PENDING_KINDS
        pending = {p.id: p for p in answerable_pairs(store, self.labeler_id, kinds)}
        ids = np.fromiter(pending, dtype=np.int64, count=len(pending))
        if scores is None:
            score = [pending[i].priority for i in ids]
        else:
            score = [scores.get(int(i), -math.inf) for i in ids]
        label_ids: list[int] = []
        for pair_id in choose(ids, score, self._rng, selection=self.cfg.selection):
            if len(label_ids) == allowance:
                break
            label_id = self._answer(store, pending[int(pair_id)])
            if label_id is not None:
                label_ids.append(label_id)
                self._answered = self.answered(store) + 1
        return label_ids

    def _answer(self, store: PreferenceStore, pair: PairRecord) -> int | None:
        """Label one pair through the queue, as a person does: lease it, look, answer. ``None``
        if the queue no longer gives it to this teacher (a person took or answered it)."""
        query = store.lease(pair.id, self.labeler_id, lease_seconds=60.0)
        if query is None:
            return None
        try:
            left = self._rewards(query.left, pair)
            right = self._rewards(query.right, pair)
            choice = str(scripted_labels(self.cfg, left[None], right[None], self._rng)[0])
            return store.submit_label(
                pair.id,
                choice,
                source="teacher",
                labeler_id=self.labeler_id,
                shown_at=query.leased_at,
            )
        except BaseException:
            store.release(self.labeler_id)
            raise

    def _rewards(self, seg: Segment, pair: PairRecord) -> np.ndarray:
        """Per-step rewards (L,) for a myopic teacher, else the segment return as shape (1,)."""
        if self.cfg.gamma < 1:
            assert self._step_rewards is not None  # checked in __init__
            rewards = np.asarray(self._step_rewards(seg), dtype=np.float64)
            if rewards.shape != (seg.length,):
                raise ValueError(
                    f"step_rewards returned shape {rewards.shape} for segment {seg.id} "
                    f"(pair {pair.id}); expected ({seg.length},)"
                )
            return rewards
        if seg.task_return is None:
            raise ValueError(
                f"teacher {self.cfg.name!r}: segment {seg.id} of pair {pair.id} has no task_return;"
                " add query segments with SegmentIn(task_return=...) so a teacher can answer them"
            )
        return np.array([seg.task_return], dtype=np.float64)
