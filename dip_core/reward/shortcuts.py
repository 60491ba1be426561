"""Can demo and agent segments be told apart by something other than the task?

A demo-vs-agent reward model is only as good as the cues it separates the two on. Two cues say
nothing about the task and are cheap to test: the **actions alone** (a scripted expert's style:
which actions it takes and in what order) and the **first step's state alone** (on a full-frame
view, a layout that identifies a demo's world). For each, a logistic regression is fitted on the
demo and agent sides of auto pairs the reward model trains on and scored on the diagnostics'
held-out pairs (other demo episodes, other replay ranges). Accuracy near 0.5: that cue does not
give demos away; near 1.0: a reward model that reads it can separate them without learning
the task. Evaluation only: nothing here feeds the reward.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from dip_core.reward.pairs import PreferenceData

MAX_TRAIN_PAIRS = 2000
"""Auto pairs a probe is fitted on (a random subset of the training ones beyond this)."""


def _sides(target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(demo side, agent side) of each of n pairs with ``target`` (n,), as indices into the
    pairs' sides stacked left then right (2n)."""
    demo_left = target > 0.5
    n, rows = len(target), np.arange(len(target))
    return np.where(demo_left, rows, rows + n), np.where(demo_left, rows + n, rows)


def probe_accuracy(
    features: np.ndarray, train: np.ndarray, test: np.ndarray, *, steps: int = 200
) -> float:
    """Held-out accuracy of a logistic regression telling demo sides (label 1) from agent
    sides (0). ``features`` (2N, F) stacks left sides then right sides; ``train`` / ``test`` are
    ``(demo_rows, agent_rows)`` into it."""
    x_tr = np.concatenate([features[train[0]], features[train[1]]]).astype(np.float32)
    y_tr = np.r_[np.ones(len(train[0])), np.zeros(len(train[1]))].astype(np.float32)
    x_te = np.concatenate([features[test[0]], features[test[1]]]).astype(np.float32)
    y_te = np.r_[np.ones(len(test[0])), np.zeros(len(test[1]))]
    mean, std = x_tr.mean(0), x_tr.std(0) + 1e-6
    xt = torch.from_numpy((x_tr - mean) / std)
    yt = torch.from_numpy(y_tr)
    w = torch.zeros(xt.shape[1], requires_grad=True)
    b = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([w, b], lr=0.05)
    for _ in range(steps):
        loss = F.binary_cross_entropy_with_logits(xt @ w + b, yt) + 1e-3 * (w**2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        logits = torch.from_numpy((x_te - mean) / std) @ w + b
    return float(((logits.numpy() > 0) == (y_te > 0.5)).mean())


def shortcut_metrics(
    data: PreferenceData,
    held: np.ndarray,
    *,
    n_actions: int,
    state_dims: np.ndarray,
    rng: np.random.Generator,
) -> dict[str, float]:
    """``reward/shortcut_actions_acc`` and ``reward/shortcut_first_step_acc`` (see the module);
    ``held`` marks the diagnostics' held-out pairs. Empty without held-out auto pairs."""
    auto = data.label_source == "auto"
    train_rows = np.flatnonzero(auto & ~held & (data.target != 0.5))
    test_rows = np.flatnonzero(auto & held & (data.target != 0.5))
    if len(train_rows) < 20 or len(test_rows) < 10:
        return {}
    if len(train_rows) > MAX_TRAIN_PAIRS:
        train_rows = rng.choice(train_rows, MAX_TRAIN_PAIRS, replace=False)
    rows = np.concatenate([train_rows, test_rows])  # only these pairs' features are built
    act = np.concatenate([data.left_act[rows], data.right_act[rows]])  # (2m, L)
    first = np.concatenate([data.left_emb[rows, 0], data.right_emb[rows, 0]])[:, state_dims]
    one_hot = np.eye(n_actions, dtype=np.float32)[act].reshape(len(act), -1)
    demo, agent = _sides(data.target[rows])
    k = len(train_rows)
    train, test = (demo[:k], agent[:k]), (demo[k:], agent[k:])
    return {
        "reward/shortcut_actions_acc": probe_accuracy(one_hot, train, test),
        "reward/shortcut_first_step_acc": probe_accuracy(first, train, test),
    }
