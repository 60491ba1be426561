"""Discrete soft actor-critic on embeddings (twin Q, exact expectations over actions).

Structure follows the discrete SAC of Christodoulou (2019) as laid out in CleanRL's
``sac_atari.py``: the critic target and the actor loss take the expectation over the policy's
action distribution exactly (there are only |A| actions), the two Q heads are one fused module
(``EnsembleMLP`` with 2 members, output (2, B, A)), and the entropy temperature is tuned towards
``target_entropy_ratio * log|A|``. One update does one forward of the online Q, one of the target
Q and two of the actor (one without gradient, for the next embeddings), and one backward pass.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
import pydantic
import torch
import torch.nn.functional as F
from torch import nn

from dip_core.learner.nets import EnsembleMLP, seeded_generator


class SACConfig(pydantic.BaseModel):
    """Discrete SAC settings (defaults: CleanRL ``sac_atari.py`` and the prototype in docs/design.md)."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    lr: float = pydantic.Field(3e-4, gt=0)
    """Adam learning rate of actor, critic and temperature."""
    adam_eps: float = pydantic.Field(1e-4, gt=0)
    """Adam epsilon (1e-4 as in CleanRL's discrete SAC; the default 1e-8 is less stable)."""
    gamma: float = pydantic.Field(0.99, ge=0, lt=1)
    """Discount factor."""
    tau: float = pydantic.Field(0.005, gt=0, le=1)
    """Polyak rate of the target Q network (1.0 = hard copy)."""
    target_update_interval: int = pydantic.Field(1, ge=1)
    """Updates between target-network Polyak steps."""
    batch_size: int = pydantic.Field(256, ge=1)
    """Transitions per update (the trainer samples them; replay + demos)."""
    hidden: int = pydantic.Field(256, ge=1)
    """Width of the hidden layers of actor and critic."""
    n_hidden: int = pydantic.Field(2, ge=1)
    """Number of hidden layers of actor and critic."""
    autotune: bool = True
    """Tune the entropy temperature alpha towards the target entropy."""
    alpha: float = pydantic.Field(0.2, gt=0)
    """Initial (autotune) or fixed temperature."""
    target_entropy_ratio: float = pydantic.Field(0.5, gt=0, le=1)
    """Target entropy = ratio * log|A|. docs/design.md: 0.5 worked on TreeChop, 0.3 hurt there once
    and is level now; 0.89 is CleanRL's. WoodPickaxe's default is 0.3 (``run.config.TASK_DEFAULTS``)."""
    max_grad_norm: float | None = pydantic.Field(None, gt=0)
    """Clip gradient norm of actor and critic (None: no clipping)."""
    value_clip: bool = False
    """Clip each bootstrapped soft value to what the rewards allow: between the smallest reward
    seen since the last relabel over ``1 - gamma`` and the largest plus the entropy bonus's
    most (``alpha * log(actions)``) over ``1 - gamma``. A critic whose targets feed on its own
    extrapolations can climb past any value the rewards could give (a WoodPickaxe DIP-RL run's
    mean Q went 4 -> 308 between 50k and 100k steps, its critic loss 1 -> 54,563); within
    those bounds it cannot. Inactive while the values stay in range."""
    entropy_rows: Literal["all", "agent"] = "all"
    """Which batch rows the temperature tunes the entropy of: ``all`` (every row) or ``agent``
    (replay rows only, when a batch has any: the policy's own states, not the demos'). Tried on
    procedural worlds against the late decay of DIP-RL and SQIL (alpha rose 0.2 -> 0.67 over 40k
    steps with ``all``): with ``agent`` alpha stayed at 0.13-0.26 but both still decayed after
    15-20k steps, so the default stays ``all``."""


class DiscreteSAC:
    """Actor, fused twin Q, target twin Q and temperature, with their optimisers."""

    def __init__(
        self,
        emb_dim: int,
        n_actions: int,
        cfg: SACConfig | None = None,
        device: str | torch.device = "cpu",
        *,
        seed: int = 0,
    ):
        self.cfg = cfg or SACConfig()
        self.emb_dim = emb_dim
        self.n_actions = n_actions
        self.device = torch.device(device)
        c, g = self.cfg, seeded_generator(seed)
        self.actor = EnsembleMLP(1, emb_dim, c.hidden, n_actions, c.n_hidden, g).to(self.device)
        self.q = EnsembleMLP(2, emb_dim, c.hidden, n_actions, c.n_hidden, g).to(self.device)
        self.q_target = EnsembleMLP(2, emb_dim, c.hidden, n_actions, c.n_hidden, g).to(self.device)
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(c.alpha), device=self.device, requires_grad=True)
        self.target_entropy = c.target_entropy_ratio * math.log(n_actions)
        # One fused Adam over critic, actor and temperature: Adam updates each parameter on its
        # own, so this is the same update as one optimiser per network (same settings, bit for
        # bit), in one kernel and one Python call instead of three (measured 3.5 -> 2.9 ms per
        # update fusing the loop over parameters, then 0.8 -> 0.5 ms of optimiser work merging).
        self._groups = {
            "q": list(self.q.parameters()),
            "actor": list(self.actor.parameters()),
            "alpha": [self.log_alpha],
        }
        self.opt = torch.optim.Adam(
            [p for ps in self._groups.values() for p in ps], lr=c.lr, eps=c.adam_eps, fused=True
        )
        self._target_params = list(self.q_target.parameters())
        self.updates = 0
        self.reset_value_range()

    def reset_value_range(self) -> None:
        """Forget the rewards seen (``value_clip``): call when every stored reward changed."""
        self._r_lo = torch.tensor(math.inf, device=self.device)
        self._r_hi = torch.tensor(-math.inf, device=self.device)

    @property
    def alpha(self) -> float:
        return self.log_alpha.detach().exp().item()

    def _logits(self, z: torch.Tensor) -> torch.Tensor:
        return self.actor(z)[0]

    def update(self, batch: Any) -> dict[str, float]:
        """One critic, actor and temperature step on ``batch`` (fields ``z, a, r, z_next, done``:
        float (B, D), int64 (B,), float (B,), float (B, D), float (B,) tensors on ``device``).

        The three losses touch disjoint parameters (the actor loss reads detached Q values, the
        temperature loss a detached entropy), so one backward pass of their sum gives each
        optimiser the same gradients as three separate passes would.
        """
        c = self.cfg
        z, a, r = batch.z, batch.a, batch.r
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            logp_next = F.log_softmax(self._logits(batch.z_next), dim=-1)
            q_next = self.q_target(batch.z_next).min(dim=0).values
            v_next = (logp_next.exp() * (q_next - alpha * logp_next)).sum(-1)
            if c.value_clip:  # no tensor leaves the device: no sync per update
                self._r_lo = torch.minimum(self._r_lo, r.min())
                self._r_hi = torch.maximum(self._r_hi, r.max())
                lo = self._r_lo / (1.0 - c.gamma)
                hi = (self._r_hi + alpha * math.log(self.n_actions)) / (1.0 - c.gamma)
                clipped = ((v_next < lo) | (v_next > hi)).float().mean()
                v_next = torch.minimum(torch.maximum(v_next, lo), hi)
            target = r + c.gamma * (1.0 - batch.done) * v_next
        q = self.q(z)  # (2, B, A)
        q_taken = q.gather(2, a.view(1, -1, 1).expand(2, -1, 1)).squeeze(2)  # (2, B)
        qf_loss = (q_taken - target).pow(2).sum(0).mean()

        logp = F.log_softmax(self._logits(z), dim=-1)
        probs = logp.exp()
        q_min = q.detach().min(dim=0).values
        actor_loss = (probs * (alpha * logp - q_min)).sum(-1).mean()
        row_entropy = -(probs.detach() * logp.detach()).sum(-1)
        entropy = row_entropy.mean()
        tuned = entropy
        if c.entropy_rows == "agent" and hasattr(batch, "is_demo"):
            agent = 1.0 - batch.is_demo
            if bool(agent.any()):
                tuned = (row_entropy * agent).sum() / agent.sum()
        loss = qf_loss + actor_loss
        alpha_loss = self.log_alpha * (tuned - self.target_entropy)
        if c.autotune:
            loss = loss + alpha_loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if c.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self._groups["q"], c.max_grad_norm)
            nn.utils.clip_grad_norm_(self._groups["actor"], c.max_grad_norm)
        self.opt.step()
        self.updates += 1
        if self.updates % c.target_update_interval == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._groups["q"], c.tau)
        values = torch.stack(
            [qf_loss, actor_loss, alpha_loss, self.log_alpha.exp(), entropy, q_taken.mean()]
        ).tolist()
        names = ["losses/qf", "losses/actor", "losses/alpha"] + [
            "charts/alpha", "charts/entropy", "charts/q_mean"
        ]  # fmt: skip
        metrics = dict(zip(names, values, strict=True))
        if c.value_clip:
            metrics["charts/values_clipped"] = float(clipped)
        if not c.autotune:
            del metrics["losses/alpha"]
        return metrics

    def bc_update(self, z: torch.Tensor, a: torch.Tensor) -> dict[str, float]:
        """One cross-entropy step of the actor towards actions ``a`` (the BC baseline; the
        optimiser skips the critic and temperature, which get no gradient)."""
        logits = self._logits(z)
        loss = F.cross_entropy(logits, a)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self._groups["actor"], self.cfg.max_grad_norm)
        self.opt.step()
        acc = (logits.argmax(-1) == a).float().mean()
        return {"losses/bc": loss.item(), "charts/bc_accuracy": acc.item()}

    def probs(self, z: np.ndarray) -> np.ndarray:
        """Action probabilities, float32 (B, A), for embeddings ``z`` (B, D)."""
        with torch.inference_mode():
            zt = torch.as_tensor(np.asarray(z, np.float32), device=self.device)
            return torch.softmax(self._logits(zt), -1).cpu().numpy()

    def act(self, z: np.ndarray, *, greedy: bool, rng: np.random.Generator) -> np.ndarray:
        """Actions int64 (B,) for embeddings ``z`` (B, D): argmax or a sample of the policy."""
        p = self.probs(z).astype(np.float64)
        if greedy:
            return p.argmax(-1).astype(np.int64)
        u = rng.random(p.shape[0])[:, None]
        cdf = np.cumsum(p, axis=-1)
        return np.minimum((u > cdf).sum(-1), self.n_actions - 1).astype(np.int64)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: networks, optimisers, temperature, update count."""
        return {
            "actor": self.actor.state_dict(),
            "q": self.q.state_dict(),
            "q_target": self.q_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "opt": self.opt.state_dict(),
            "updates": torch.tensor(self.updates),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict()`` (e.g. read with ``torch.load(weights_only=True)``)."""
        self.actor.load_state_dict(state["actor"])
        self.q.load_state_dict(state["q"])
        self.q_target.load_state_dict(state["q_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.opt.load_state_dict(state["opt"] if "opt" in state else _merged_opt_state(state))
        self.updates = int(state["updates"])


def _merged_opt_state(state: dict[str, Any]) -> dict[str, Any]:
    """The one optimiser's state from a checkpoint written with one Adam per network
    (``q_opt``, ``actor_opt``, ``alpha_opt``: the parameters in this order, same settings)."""
    merged: dict[int, Any] = {}
    offset = 0
    for key in ("q_opt", "actor_opt", "alpha_opt"):
        (group,) = state[key]["param_groups"]
        index = {p: offset + i for i, p in enumerate(group["params"])}
        merged.update({index[int(p)]: s for p, s in state[key]["state"].items()})
        offset += len(group["params"])
    group = dict(state["q_opt"]["param_groups"][0], params=list(range(offset)))
    return {"state": merged, "param_groups": [group]}
