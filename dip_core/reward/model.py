"""Reward model on (embedding, action), trained with Bradley-Terry on segment returns.

``P(left > right) = sigmoid(R_left - R_right)`` with ``R = sum_t r(z_t, a_t)`` (Christiano et al.
2017; PEBBLE; the paper's eq. 1). Targets are soft: 1 (left preferred), 0 (right), 0.5 (equal);
each pair has a weight. Regularisation as in the paper: AdamW weight decay plus an L2 penalty on
the predicted rewards, ``reward_l2 * mean over pairs of sum_t r_t^2`` (both segments). docs/design.md:
a coefficient of 0.1 gave per-step rewards no bigger than the entropy bonus and collapsed; 1.0
rose steadily, hence the default.

An optional ensemble of ``k`` members is one fused ``EnsembleMLP``; each member sees its own
bootstrap resample of every minibatch. ``reward`` returns the ensemble mean, standardised with
statistics of the transitions seen in the preference data (agent and demo segments), so the
scale the agent sees does not drift between refits (``fit_normaliser`` to use other samples).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import time
from typing import Literal

import numpy as np
import pydantic
import torch
import torch.nn.functional as F
from torch import nn

from dip_core.learner.nets import EnsembleMLP, seeded_generator
from dip_core.reward.pairs import PreferencePairs

logger = logging.getLogger(__name__)


class PatchWindow(pydantic.BaseModel):
    """A rectangle of an embedding's patches (rows and columns, half-open ranges)."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    rows: tuple[int, int]
    cols: tuple[int, int]

    @pydantic.model_validator(mode="after")
    def _ordered(self) -> PatchWindow:
        for name, (lo, hi) in (("rows", self.rows), ("cols", self.cols)):
            if not 0 <= lo < hi:
                raise ValueError(f"{name}={[lo, hi]}: expected 0 <= start < stop")
        return self


def view_index(view: tuple[PatchWindow, ...], patches: int, codes: int) -> np.ndarray:
    """Embedding dims of the patches in ``view``, for a patch encoder's layout (codes, rows,
    columns) with ``patches`` per side and ``codes`` values per patch."""
    cells = sorted({(r, c) for w in view for r in range(*w.rows) for c in range(*w.cols)})
    for r, c in cells:
        if r >= patches or c >= patches:
            raise ValueError(
                f"reward view: patch (row {r}, column {c}) is outside the encoder's"
                f" {patches}x{patches} patch grid"
            )
    flat = np.array([r * patches + c for r, c in cells])
    return (np.arange(codes)[:, None] * patches * patches + flat[None, :]).reshape(-1)


class RewardConfig(pydantic.BaseModel):
    """Reward model and reward training settings."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    hidden: int = pydantic.Field(256, ge=1)
    """Width of the hidden layers."""
    n_hidden: int = pydantic.Field(2, ge=1)
    """Number of hidden layers."""
    ensemble_size: int = pydantic.Field(3, ge=1)
    """Members of the ensemble (1: a single model, no disagreement estimate)."""
    lr: float = pydantic.Field(3e-4, gt=0)
    """AdamW learning rate (NotYourRL / PEBBLE)."""
    weight_decay: float = pydantic.Field(1e-4, ge=0)
    """AdamW weight decay (the paper's weight regularisation)."""
    reward_l2: float = pydantic.Field(1.0, ge=0)
    """Coefficient of the L2 penalty: mean over pairs of sum over both segments' steps of r^2."""
    batch_size: int = pydantic.Field(64, ge=1)
    """Pairs per gradient step."""
    max_iters: int = pydantic.Field(2000, ge=1)
    """Upper bound on gradient steps per ``train_reward`` call."""
    eval_every: int = pydantic.Field(50, ge=1)
    """Gradient steps between held-out evaluations (early stopping checks)."""
    patience: int = pydantic.Field(5, ge=1)
    """Stop after this many evaluations without a held-out loss improvement; keep the best."""
    actions: bool = True
    """The reward reads the action (``r(z, a)``, the paper); ``False``: the state only
    (``r(z)``). A demo-vs-agent model can tell a sampling agent from a scripted expert by its
    actions alone; a state-only reward cannot."""
    precision: Literal["float32", "bfloat16"] = "float32"
    """Arithmetic of the fit's gradient steps (the weights, evaluation and the reward the agent
    gets stay float32). bfloat16 uses the CPU's matrix units where it has them (AMX, AVX-512
    BF16), several times faster per step; elsewhere it is emulated and slower."""
    normalise: bool = True
    """Standardise ``reward`` with the mean/std of the raw reward over the training transitions."""
    pu_prior: float = pydantic.Field(0.0, ge=0, lt=1)
    """Positive-unlabelled auto labels: the share of agent segments assumed as good as a demo
    segment. 0: every auto pair says "demo better" (the paper). Above 0, the auto pairs' loss is
    the non-negative PU estimate of the loss on truly worse agent segments (nnPU, Kiryo et al.
    2017, for Bradley-Terry pairs): their mean loss minus ``pu_prior`` times the same loss on
    pairs of two demo segments, floored at 0, plus ``pu_prior`` times a tie loss on those demo
    pairs. Once the model separates demos from agent segments as well as a ``pu_prior`` share
    of demo-like agent segments allows, auto pairs stop pushing, so an agent that acts like the
    demos is not pushed apart from them on cues that have nothing to do with the task."""
    pu_mode: Literal["nnpu", "reliable"] = "nnpu"
    """How ``pu_prior`` reads the auto pairs. ``nnpu``: the non-negative PU estimate above (it
    bounds the auto pairs' mean loss, so the model may still rank every agent segment below
    every demo, with small margins). ``reliable``: in each minibatch the ``pu_prior`` share of
    auto pairs whose agent segment the model rates closest to its demo segment (or above it)
    does not train; the rest, the reliable "demo better" pairs, train as ordinary pairs (the
    two-step PU recipe: fit on the unlabelled samples that look least like positives). The
    agent segments the model already finds most demo-like are never pushed down. Measured on
    WoodPickaxe (100k steps, 2 data seeds): it collapsed below the default (docs/woodpickaxe.md),
    so ``nnpu`` stays."""
    pessimism: float = pydantic.Field(0.0, ge=0)
    """The agent's reward is the ensemble mean minus ``pessimism`` times the members' std (in
    the standardised scale): where the members disagree, the state is one the preference data
    says little about, and a reward that pays there can be optimised away from the task. 0: the
    mean (the paper). Diagnostics, query selection and the fit read the mean either way."""
    view: tuple[PatchWindow, ...] | None = None
    """Patches of a patch encoder's embedding the model sees (``None``: the whole embedding). A
    window around the agent keeps the reward on what the agent does: with the whole frame, a
    demo-vs-agent model can tell demos apart by their worlds' layout alone."""


@dataclasses.dataclass(frozen=True)
class RewardTrainReport:
    """Outcome of one ``train_reward`` call."""

    iterations: int
    """Gradient steps taken."""
    train_loss: float
    """Bradley-Terry loss (weighted, without penalties) on the training pairs."""
    train_accuracy: float
    """Share of non-tie training pairs ranked correctly by the ensemble mean."""
    holdout_loss: float | None
    """Bradley-Terry loss on the held-out pairs (None without a holdout)."""
    holdout_accuracy: float | None
    """Share of non-tie held-out pairs ranked correctly (None without a holdout)."""
    stopped_early: bool
    """True when the held-out loss stopped improving before ``max_iters``."""
    n_train: int
    """Training pairs."""
    n_holdout: int
    """Held-out pairs."""
    reward_mean: float
    """Mean raw per-step reward over the training transitions (the normaliser's shift)."""
    reward_std: float
    """Std of the raw per-step reward over the training transitions (the normaliser's scale)."""
    seconds: float
    """Wall-clock time."""


class RewardModel(nn.Module):
    """Ensemble MLP ``r(z, a)`` on embeddings and one-hot actions.

    ``patch_grid=(patches, codes)`` describes a patch encoder's embedding; with ``cfg.view`` the
    model reads only those patches' dims.
    """

    def __init__(
        self,
        emb_dim: int,
        n_actions: int,
        cfg: RewardConfig | None = None,
        *,
        seed=0,
        patch_grid: tuple[int, int] | None = None,
    ):
        super().__init__()
        self.cfg = cfg or RewardConfig()
        self.emb_dim, self.n_actions = emb_dim, n_actions
        c = self.cfg
        index = None
        if c.view is not None:
            if patch_grid is None:
                raise ValueError(
                    "reward.view needs a patch encoder (ae.arch='patch'); set reward.view=null"
                    " for this encoder"
                )
            dims = view_index(c.view, *patch_grid)
            # Dims past the patch codes are extra inputs (the step encoder's ``changed``):
            # always read.
            extra = np.arange(patch_grid[0] ** 2 * patch_grid[1], emb_dim)
            index = torch.from_numpy(np.concatenate([dims, extra]))
        self.input_index = index
        frame_dims = emb_dim if patch_grid is None else patch_grid[0] ** 2 * patch_grid[1]
        self.state_index = np.arange(min(frame_dims, emb_dim)) if index is None else dims
        """Dims of the frame the model reads, without the step inputs (diagnostics)."""
        in_dim = emb_dim if index is None else len(index)
        g = seeded_generator(seed)
        in_dim += n_actions if c.actions else 0
        self.net = EnsembleMLP(c.ensemble_size, in_dim, c.hidden, 1, c.n_hidden, g)
        self.register_buffer("norm_mean", torch.zeros(()))
        self.register_buffer("norm_std", torch.ones(()))

    def view(self, z: torch.Tensor) -> torch.Tensor:
        """The dims of embeddings ``z`` (..., D) the model reads (``cfg.view``)."""
        return z if self.input_index is None else z.index_select(-1, self.input_index)

    def raw_members(
        self, z: torch.Tensor, a: torch.Tensor, *, per_member: bool = False, viewed: bool = False
    ) -> torch.Tensor:
        """Unnormalised per-member rewards (k, *batch) for ``z`` (*batch, D), ``a`` (*batch,).

        With ``per_member`` the inputs carry a leading member axis, (k, *batch, D) and
        (k, *batch), and member ``i`` scores its own rows. ``viewed``: ``z`` already went
        through :meth:`view`.
        """
        return self.raw_of_inputs(self.inputs(z, a, viewed=viewed), per_member=per_member)

    def inputs(self, z: torch.Tensor, a: torch.Tensor, *, viewed: bool = False) -> torch.Tensor:
        """The network's input rows (*batch, in): the viewed embedding, then the one-hot
        action (``cfg.actions``)."""
        if not viewed:
            z = self.view(z)
        if not self.cfg.actions:
            return z
        return torch.cat([z, F.one_hot(a.long(), self.n_actions).to(z.dtype)], dim=-1)

    def raw_of_inputs(self, x: torch.Tensor, *, per_member: bool = False) -> torch.Tensor:
        """:meth:`raw_members` of input rows ``x`` built by :meth:`inputs`."""
        k = self.cfg.ensemble_size
        if per_member:
            return self.net(x.reshape(k, -1, x.shape[-1])).reshape(k, *x.shape[1:-1])
        return self.net(x.reshape(-1, x.shape[-1])).reshape(k, *x.shape[:-1])

    def _normalise(self, r: torch.Tensor) -> torch.Tensor:
        if not self.cfg.normalise:
            return r
        return (r - self.norm_mean) / self.norm_std

    @torch.no_grad()
    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Normalised ensemble-mean reward (B,) for ``z`` (B, D) float and ``a`` (B,) int, less
        ``cfg.pessimism`` times the members' standardised std."""
        members = self.raw_members(z, a)
        r = self._normalise(members.mean(0))
        if self.cfg.pessimism > 0 and members.shape[0] > 1:
            scale = self.norm_std if self.cfg.normalise else 1.0
            r = r - self.cfg.pessimism * members.std(0) / scale
        return r

    @torch.no_grad()
    def segment_returns(
        self, emb: torch.Tensor | np.ndarray, act: torch.Tensor | np.ndarray, *, members=False
    ) -> torch.Tensor:
        """Sum of normalised rewards over segments: (N,) ensemble mean, or (k, N) per member."""
        emb_t, act_t = torch.as_tensor(emb, dtype=torch.float32), torch.as_tensor(act)
        r = self._normalise(self.raw_members(emb_t, act_t)).sum(-1)  # (k, N)
        return r if members else r.mean(0)

    @torch.no_grad()
    def disagreement(self, left_emb, left_act, right_emb, right_act) -> torch.Tensor:
        """Ensemble std of ``R_left - R_right`` per pair (N,); zeros for a single model."""
        diff = self.segment_returns(left_emb, left_act, members=True) - self.segment_returns(
            right_emb, right_act, members=True
        )
        if diff.shape[0] < 2:
            return torch.zeros(diff.shape[1])
        return diff.std(0)

    @torch.no_grad()
    def fit_normaliser(self, z: torch.Tensor, a: torch.Tensor) -> tuple[float, float]:
        """Set the reward standardisation from transitions ``z`` (B, D), ``a`` (B,)."""
        return self._set_normaliser(self.raw_members(z, a).mean(0))

    def _set_normaliser(self, r: torch.Tensor) -> tuple[float, float]:
        """Standardise with the mean/std of raw ensemble-mean rewards ``r`` (B,)."""
        mean, std = float(r.mean()), float(r.std()) if r.numel() > 1 else 1.0
        self.norm_mean.fill_(mean)
        self.norm_std.fill_(max(std, 1e-6))
        return mean, std


def _bt_terms(model: RewardModel, data: _Tensors, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per-member raw segment returns and summed squared rewards for pair indices ``idx``.

    ``idx`` is (B,) (all members see the same pairs) or (k, B) (one bootstrap per member).
    Returns ``(left returns (k, B), right returns (k, B), sq (k, B))``.
    """
    per_member = idx.dim() == 2
    r_left = model.raw_of_inputs(data.left[idx], per_member=per_member)
    r_right = model.raw_of_inputs(data.right[idx], per_member=per_member)
    sq = (r_left**2).sum(-1) + (r_right**2).sum(-1)
    return r_left.sum(-1), r_right.sum(-1), sq


@dataclasses.dataclass(frozen=True)
class _Tensors:
    left: torch.Tensor
    """Left segments' network inputs (N, L, in): :meth:`RewardModel.inputs`."""
    right: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor

    @classmethod
    def of(cls, data: PreferencePairs, rows: np.ndarray, model: RewardModel) -> _Tensors:
        """Rows ``rows`` of ``data`` as the network's inputs, built once per fit (not per
        minibatch: the gather of full embeddings was a quarter of the fit's time, and the
        one-hot actions and their concatenation ~7% of each step)."""

        index = torch.as_tensor(rows, dtype=torch.int64)

        def t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x)[rows], dtype=dtype)

        def inputs(emb: np.ndarray, act: np.ndarray) -> torch.Tensor:
            # the model's dims first, then the rows: no copy of whole embeddings (at 10k pairs
            # that was ~0.5 GB of fresh memory per fit). numpy's take gathers the last axis
            # ~8x faster than torch's index_select (0.05 s against 0.39 s at 10k pairs).
            x = np.asarray(emb, np.float32)
            if model.input_index is not None:
                x = np.take(x, model.input_index.numpy(), axis=-1)
            elif not x.flags.writeable:
                x = x.copy()
            z = torch.from_numpy(x).index_select(0, index)
            return model.inputs(z, t(act, torch.int64), viewed=True)

        return cls(
            left=inputs(data.left_emb, data.left_act),
            right=inputs(data.right_emb, data.right_act),
            target=t(data.target, torch.float32),
            weight=t(data.weight, torch.float32),
        )

    def __len__(self) -> int:
        return int(self.target.shape[0])


@torch.no_grad()
def _evaluate(model: RewardModel, data: _Tensors) -> tuple[float, float]:
    """(weighted BT loss, accuracy on non-tie pairs) of the ensemble mean."""
    n, length = data.left.shape[:2]
    x = torch.cat([data.left, data.right]).flatten(0, -2)
    returns = _chunked_raw(model, x).reshape(2, n, length).sum(-1)
    return _scores(returns[0] - returns[1], data)


@torch.no_grad()
def _chunked_raw(model: RewardModel, x: torch.Tensor, chunk: int = 8192):
    """Raw ensemble-mean rewards (B,) of input rows ``x`` (B, in), ``chunk`` rows at a time:
    hidden activations of a whole 10k-pair store would take ~0.3 GB per layer, and fresh memory
    is slow to fault in."""
    parts = [model.raw_of_inputs(x[i : i + chunk]).mean(0) for i in range(0, len(x), chunk)]
    return torch.cat(parts) if parts else torch.zeros(0)


def _scores(diff: torch.Tensor, data: _Tensors) -> tuple[float, float]:
    """(weighted BT loss, accuracy on non-tie pairs) of ensemble-mean return differences."""
    loss = F.binary_cross_entropy_with_logits(diff, data.target, reduction="none")
    loss = float((loss * data.weight).sum() / data.weight.sum().clamp_min(1e-8))
    decided = data.target != 0.5
    if not bool(decided.any()):
        return loss, float("nan")
    correct = (diff[decided] > 0) == (data.target[decided] > 0.5)
    return loss, float(correct.float().mean())


def _split(n: int, holdout_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    perm = rng.permutation(n)
    n_hold = int(round(n * holdout_fraction)) if n >= 10 else 0
    return perm[n_hold:], perm[:n_hold]


def train_reward(
    model: RewardModel,
    data: PreferencePairs,
    cfg: RewardConfig | None = None,
    rng: np.random.Generator | None = None,
    *,
    holdout_fraction: float = 0.1,
    holdout: np.ndarray | None = None,
    exclude: np.ndarray | None = None,
    auto: np.ndarray | None = None,
) -> RewardTrainReport:
    """Fit ``model`` to preference pairs ``data`` with Bradley-Terry, early-stopping on a holdout.

    The early-stopping holdout is ``holdout`` (a bool mask over the pairs) when given, else a
    random ``holdout_fraction``. A model refit every round must be given the same holdout each
    round (a fixed mask), or last round's training pairs land in it. Pairs where ``exclude`` (a
    bool mask) is true are neither trained nor scored on. ``auto`` (a bool mask) marks the
    demo-vs-agent auto pairs that ``cfg.pu_prior`` treats as positive-unlabelled (default: none,
    every pair is an ordinary Bradley-Terry pair). Keeps the parameters with
    the best held-out loss; refits the normaliser on all transitions of the training pairs.
    ``model`` is updated in place.
    """
    cfg = cfg or model.cfg
    rng = rng if rng is not None else np.random.default_rng(0)
    t0 = time.perf_counter()
    if holdout is not None:
        train_rows, hold_rows = np.flatnonzero(~holdout), np.flatnonzero(holdout)
    else:
        train_rows, hold_rows = _split(len(data.target), holdout_fraction, rng)
    if exclude is not None:
        train_rows, hold_rows = train_rows[~exclude[train_rows]], hold_rows[~exclude[hold_rows]]
    if train_rows.size == 0:
        raise ValueError("train_reward needs at least one training pair")
    train, hold = _Tensors.of(data, train_rows, model), _Tensors.of(data, hold_rows, model)
    pu = cfg.pu_prior > 0 and auto is not None and bool(auto[train_rows].any())
    is_auto = torch.as_tensor(auto[train_rows] if pu else np.zeros(len(train_rows), bool))
    # fused: one kernel per step, not a loop over the weights (0.4 ms against 1.8 ms a step)
    opt = torch.optim.AdamW(
        model.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True
    )
    gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
    best = (float("inf"), copy.deepcopy(model.net.state_dict()))
    bad_evals, it, stopped = 0, 0, False
    k, n = cfg.ensemble_size, len(train)
    model.train()
    for it in range(1, cfg.max_iters + 1):
        idx = torch.randint(0, n, (k, min(cfg.batch_size, n)), generator=gen)
        with torch.autocast("cpu", torch.bfloat16, enabled=cfg.precision == "bfloat16"):
            ret_left, ret_right, sq = _bt_terms(model, train, idx)
        ret_left, ret_right, sq = ret_left.float(), ret_right.float(), sq.float()
        target = train.target[idx]
        bce = F.binary_cross_entropy_with_logits(ret_left - ret_right, target, reduction="none")
        w = train.weight[idx]
        if pu and cfg.pu_mode == "reliable":
            w = w * _reliable(ret_left, ret_right, target, is_auto[idx], cfg.pu_prior)
        elif pu:
            bce = _pu_loss(ret_left, ret_right, bce, target, is_auto[idx], cfg.pu_prior, gen)
        loss = (bce * w).sum(-1) / w.sum(-1).clamp_min(1e-8) + cfg.reward_l2 * sq.mean(-1)
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        opt.step()
        if len(hold) and it % cfg.eval_every == 0:
            hold_loss, _ = _evaluate(model, hold)
            if hold_loss < best[0] - 1e-4:
                best, bad_evals = (hold_loss, copy.deepcopy(model.net.state_dict())), 0
            else:
                bad_evals += 1
                if bad_evals >= cfg.patience:
                    stopped = True
                    break
    if len(hold) and best[0] < float("inf"):
        model.net.load_state_dict(best[1])
    model.eval()
    return _report(model, train, hold, it, stopped, time.perf_counter() - t0)


def _demo_agent(
    ret_left: torch.Tensor, ret_right: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """An auto pair's returns as (demo side, agent side): the demo is the side ``target`` prefers."""
    demo_left = target > 0.5
    return torch.where(demo_left, ret_left, ret_right), torch.where(demo_left, ret_right, ret_left)


@torch.no_grad()
def _reliable(
    ret_left: torch.Tensor,
    ret_right: torch.Tensor,
    target: torch.Tensor,
    auto: torch.Tensor,
    prior: float,
) -> torch.Tensor:
    """Weights (k, B) for ``pu_mode="reliable"``: 0 on the ``prior`` share (rounded down) of each
    member's auto pairs with the smallest demo-minus-agent margin, 1 on every other pair."""
    r_demo, r_agent = _demo_agent(ret_left, ret_right, target)
    margin = torch.where(auto, r_demo - r_agent, torch.full_like(r_demo, float("inf")))
    skip_n = torch.floor(prior * auto.sum(-1, keepdim=True).float())
    rank = margin.argsort(-1).argsort(-1)  # 0: the agent segment closest to its demo
    return (~(auto & (rank < skip_n))).to(ret_left.dtype)


def _pu_loss(
    ret_left: torch.Tensor,
    ret_right: torch.Tensor,
    bce: torch.Tensor,
    target: torch.Tensor,
    auto: torch.Tensor,
    prior: float,
    gen: torch.Generator,
) -> torch.Tensor:
    """Per-pair losses (k, B): ``bce`` with each auto pair's loss replaced by its share of the
    non-negative PU estimate (the same value on every auto pair of a member's batch, so the
    caller's weighted mean gives the estimate its auto pairs' weight).

    Demo segments of the batch paired at random (``i`` with ``perm[i]``) stand in for agent
    segments drawn from the demos' own distribution: with ``l(m) = softplus(-m)`` the loss of a
    "demo better" pair of margin ``m``, the loss on truly worse agent segments is estimated as
    ``mean_auto l(R_demo - R_agent) - prior * mean l(R_demo_i - R_demo_perm[i])``, floored at 0,
    and the demo-like share trains as ties, ``prior * mean bce(R_demo_i - R_demo_perm[i], 0.5)``.
    """
    r_demo, r_agent = _demo_agent(ret_left, ret_right, target)
    perm = torch.randperm(r_demo.shape[-1], generator=gen)
    both = (auto & auto[..., perm]).float()  # demo pairs need two auto pairs' demo sides
    a = auto.float()
    n_auto, n_both = a.sum(-1).clamp_min(1.0), both.sum(-1).clamp_min(1.0)
    unlabelled = (F.softplus(r_agent - r_demo) * a).sum(-1) / n_auto
    m = r_demo - r_demo[..., perm]
    as_negative = (F.softplus(-m) * both).sum(-1) / n_both
    tie = (F.binary_cross_entropy_with_logits(m, torch.full_like(m, 0.5), reduction="none")
           * both).sum(-1) / n_both  # fmt: skip
    estimate = (unlabelled - prior * as_negative).clamp_min(0.0) + prior * tie  # (k,)
    return torch.where(auto, estimate.unsqueeze(-1), bce)


def _report(model, train: _Tensors, hold: _Tensors, it: int, stopped: bool, secs: float):
    # One pass over the training transitions for both the normaliser and the training scores.
    raw = _chunked_raw(model, torch.cat([train.left, train.right]).flatten(0, -2))
    mean, std = model._set_normaliser(raw) if model.cfg.normalise else (0.0, 1.0)
    returns = raw.reshape(2, len(train), -1).sum(-1)  # (left / right, pairs)
    train_loss, train_acc = _scores(returns[0] - returns[1], train)
    hold_loss, hold_acc = _evaluate(model, hold) if len(hold) else (None, None)
    report = RewardTrainReport(
        iterations=it,
        train_loss=train_loss,
        train_accuracy=train_acc,
        holdout_loss=hold_loss,
        holdout_accuracy=hold_acc,
        stopped_early=stopped,
        n_train=len(train),
        n_holdout=len(hold),
        reward_mean=mean,
        reward_std=std,
        seconds=secs,
    )
    logger.debug("reward model: %s", report)
    return report
