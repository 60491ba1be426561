"""Discrete SAC solves a tiny chain; BC on expert data matches the expert; resume round trip."""

from __future__ import annotations

import numpy as np
import torch

from dip_core.learner.mixing import env_reward, relabel, sample_mixed
from dip_core.learner.replay import EmbeddingReplay
from dip_core.learner.sac import DiscreteSAC, SACConfig

torch.set_num_threads(1)
N_STATES, GOAL, N_ACTIONS, HORIZON = 8, 7, 4, 20  # actions: left, right, stay, stay


def embed(states: np.ndarray) -> np.ndarray:
    return np.eye(N_STATES, dtype=np.float32)[states]


def step(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    move = np.where(a == 0, -1, np.where(a == 1, 1, 0))
    return np.clip(s + move, 0, N_STATES - 1)


def greedy_rollout(agent: DiscreteSAC, start: int) -> int:
    """Steps the greedy policy needs to reach the goal from ``start`` (HORIZON + 1: never)."""
    s = np.array([start])
    for t in range(HORIZON):
        s = step(s, agent.act(embed(s), greedy=True, rng=np.random.default_rng(0)))
        if s[0] == GOAL:
            return t + 1
    return HORIZON + 1


def test_sac_solves_chain() -> None:
    rng = np.random.default_rng(0)
    num_envs = 4
    agent = DiscreteSAC(N_STATES, N_ACTIONS, SACConfig(hidden=64, batch_size=128), seed=0)
    rb = EmbeddingReplay(capacity=20_000, emb_dim=N_STATES, num_envs=num_envs)
    s = rng.integers(0, GOAL, num_envs)
    t = np.zeros(num_envs, int)
    for it in range(2500):
        a = agent.act(embed(s), greedy=False, rng=rng) if it > 100 else rng.integers(0, 4, 4)
        s2 = step(s, a)
        # reward 1 for every step at the goal; episodes end by time limit only (a terminal goal
        # would be worth less than the entropy bonus of wandering on: see docs/design.md)
        term = np.zeros(num_envs, bool)
        t += 1
        trunc = t >= HORIZON
        rb.add(embed(s), a, embed(s2), term, trunc, (s2 == GOAL).astype(np.float32))
        reset = term | trunc
        s = np.where(reset, rng.integers(0, GOAL, num_envs), s2)
        t[reset] = 0
        if it >= 100:
            batch = relabel(sample_mixed(rb, None, 128, 0.0, rng), env_reward)
            metrics = agent.update(batch)
    assert set(metrics) >= {"losses/qf", "losses/actor", "losses/alpha", "charts/alpha"}
    steps = [greedy_rollout(agent, s0) for s0 in range(GOAL)]
    assert steps == [GOAL - s0 for s0 in range(GOAL)], f"greedy steps to goal: {steps}"


def test_bc_matches_expert() -> None:
    rng = np.random.default_rng(1)
    agent = DiscreteSAC(N_STATES, N_ACTIONS, SACConfig(hidden=64), seed=1)
    expert = np.array([1, 1, 0, 3, 2, 1, 0, 3])  # an arbitrary state -> action table
    for _ in range(600):
        s = rng.integers(0, N_STATES, 128)
        metrics = agent.bc_update(torch.from_numpy(embed(s)), torch.from_numpy(expert[s]))
    states = np.arange(N_STATES)
    assert np.array_equal(agent.act(embed(states), greedy=True, rng=rng), expert)
    assert metrics["charts/bc_accuracy"] == 1.0
    probs = agent.probs(embed(states))
    assert np.all(probs[states, expert] > 0.9)


def test_state_dict_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(2)
    a1 = DiscreteSAC(N_STATES, N_ACTIONS, SACConfig(hidden=32), seed=3)
    rb = EmbeddingReplay(capacity=500, emb_dim=N_STATES, num_envs=1)
    for _ in range(200):
        s = rng.integers(0, N_STATES, 1)
        a = rng.integers(0, N_ACTIONS, 1)
        rb.add(embed(s), a, embed(step(s, a)), step(s, a) == GOAL, np.array([False]))
    batch = relabel(sample_mixed(rb, None, 64, 0.0, rng), env_reward)
    for _ in range(5):
        a1.update(batch)
    torch.save(a1.state_dict(), tmp_path / "agent.pt")
    a2 = DiscreteSAC(N_STATES, N_ACTIONS, SACConfig(hidden=32), seed=99)
    a2.load_state_dict(torch.load(tmp_path / "agent.pt", weights_only=True))
    assert a2.alpha == a1.alpha and a2.updates == 5
    m1, m2 = a1.update(batch), a2.update(batch)
    assert m1 == m2, "resumed agent must continue identically (optimiser state included)"


def _per_network_opt_state(state: dict) -> dict:
    """``state`` as checkpoints before one shared optimiser held it: one Adam per network
    (``q_opt``, ``actor_opt``, ``alpha_opt``), each numbering its parameters from 0."""
    old = {k: v for k, v in state.items() if k != "opt"}
    group, at = state["opt"]["param_groups"][0], 0
    for key, n in (("q_opt", 6), ("actor_opt", 6), ("alpha_opt", 1)):
        old[key] = {
            "state": {i - at: s for i, s in state["opt"]["state"].items() if at <= i < at + n},
            "param_groups": [dict(group, params=list(range(n)))],
        }
        at += n
    assert at == len(group["params"])
    return old


def test_checkpoint_with_one_optimiser_per_network_resumes_identically(tmp_path) -> None:
    batch = _random_batch(6, 64)
    a1 = DiscreteSAC(10, N_ACTIONS, SACConfig(hidden=16), seed=2)
    for _ in range(4):
        a1.update(batch)
    torch.save(_per_network_opt_state(a1.state_dict()), tmp_path / "old.pt")
    a2 = DiscreteSAC(10, N_ACTIONS, SACConfig(hidden=16), seed=8)
    a2.load_state_dict(torch.load(tmp_path / "old.pt", weights_only=True))
    for _ in range(3):
        assert a1.update(batch) == a2.update(batch)
    for x, y in zip(a1.state_dict()["q"].values(), a2.state_dict()["q"].values(), strict=True):
        assert torch.equal(x, y)


def _three_pass_update(agent: DiscreteSAC, batch) -> None:
    """The textbook order: critic step, then actor step on the pre-step Q, then temperature."""
    c = agent.cfg
    opts = [torch.optim.Adam(p, lr=c.lr, eps=c.adam_eps) for p in
            (agent.q.parameters(), agent.actor.parameters(), [agent.log_alpha])]  # fmt: skip
    alpha = agent.log_alpha.exp().detach()
    with torch.no_grad():
        logp_next = torch.log_softmax(agent.actor(batch.z_next)[0], -1)
        q_next = agent.q_target(batch.z_next).min(0).values
        v_next = (logp_next.exp() * (q_next - alpha * logp_next)).sum(-1)
        target = batch.r + c.gamma * (1 - batch.done) * v_next
    q = agent.q(batch.z)
    q_taken = q.gather(2, batch.a.view(1, -1, 1).expand(2, -1, 1)).squeeze(2)
    opts[0].zero_grad()
    ((q_taken - target) ** 2).sum(0).mean().backward()
    opts[0].step()
    logp = torch.log_softmax(agent.actor(batch.z)[0], -1)
    actor_loss = (logp.exp() * (alpha * logp - q.detach().min(0).values)).sum(-1).mean()
    opts[1].zero_grad()
    actor_loss.backward()
    opts[1].step()
    entropy = -(logp.exp() * logp).sum(-1).detach().mean()
    opts[2].zero_grad()
    (agent.log_alpha * (entropy - agent.target_entropy)).backward()
    opts[2].step()


def _random_batch(seed: int, b: int, **fields):
    """A batch of random 10-d transitions (``done`` in 20% of rows); ``fields`` replace or add."""
    from types import SimpleNamespace

    g = torch.Generator().manual_seed(seed)
    batch = SimpleNamespace(
        z=torch.randn(b, 10, generator=g), a=torch.randint(0, N_ACTIONS, (b,), generator=g),
        r=torch.randn(b, generator=g), z_next=torch.randn(b, 10, generator=g),
        done=(torch.rand(b, generator=g) < 0.2).float(),
    )  # fmt: skip
    for name, value in fields.items():
        setattr(batch, name, value)
    return batch


def test_one_backward_update_matches_three_passes() -> None:
    batch = _random_batch(3, 64)
    cfg = SACConfig(hidden=32, lr=1e-2)  # a large step, so a wrong gradient would show
    fused, reference = (
        DiscreteSAC(10, N_ACTIONS, cfg, seed=5),
        DiscreteSAC(10, N_ACTIONS, cfg, seed=5),
    )
    before = [p.detach().clone() for p in fused.actor.parameters()]
    fused.update(batch)
    _three_pass_update(reference, batch)
    for net in ("actor", "q"):
        for x, y in zip(getattr(fused, net).parameters(), getattr(reference, net).parameters(),
                        strict=True):  # fmt: skip
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused.log_alpha, reference.log_alpha)
    assert not all(torch.equal(x, y) for x, y in zip(before, fused.actor.parameters(), strict=True))


def test_temperature_tunes_the_entropy_of_agent_rows() -> None:
    b = 32
    batch = _random_batch(4, b, done=torch.zeros(b), is_demo=(torch.arange(b) >= 20).float())
    batch.z[20:] *= 50.0  # demo rows far out: the policy is more decided there
    for rows, mask in (("agent", slice(0, 20)), ("all", slice(0, b))):
        agent = DiscreteSAC(10, N_ACTIONS, SACConfig(hidden=16, entropy_rows=rows), seed=1)
        with torch.no_grad():
            logp = torch.log_softmax(agent.actor(batch.z)[0], -1)
            entropy = -(logp.exp() * logp).sum(-1)[mask].mean()
            want = float(agent.log_alpha * (entropy - agent.target_entropy))
        got = agent.update(batch)["losses/alpha"]
        assert abs(got - want) < 1e-5, (rows, got, want)
    # the two choices differ on this batch (demo rows are a third of it)
    with torch.no_grad():
        ent = -(logp.exp() * logp).sum(-1)
    assert abs(float(ent[:20].mean() - ent.mean())) > 0.01


def test_value_clip_keeps_targets_within_what_the_rewards_allow() -> None:
    """A target critic whose values have run away (scaled up 1,000 times) is clipped to the
    rewards' bounds, and a fresh one is left alone; a relabel forgets the rewards seen."""
    from types import SimpleNamespace

    cfg = SACConfig(hidden=16, batch_size=32, gamma=0.9, value_clip=True)
    agent = DiscreteSAC(4, 3, cfg, seed=0)
    g = torch.Generator().manual_seed(0)
    batch = SimpleNamespace(
        z=torch.randn(32, 4, generator=g), a=torch.randint(0, 3, (32,), generator=g),
        r=torch.randn(32, generator=g), z_next=torch.randn(32, 4, generator=g),
        done=torch.zeros(32),
    )  # fmt: skip
    assert agent.update(batch)["charts/values_clipped"] == 0.0, "in range: untouched"
    with torch.no_grad():
        for p in agent.q_target.parameters():
            p.mul_(1000.0)
    assert agent.update(batch)["charts/values_clipped"] > 0.9
    hi = (float(batch.r.max()) + agent.alpha * np.log(3)) / (1 - cfg.gamma)
    assert float(agent._r_hi) == float(batch.r.max()) and hi < 40
    agent.reset_value_range()
    assert float(agent._r_lo) == float("inf") and float(agent._r_hi) == float("-inf")
    plain = DiscreteSAC(4, 3, SACConfig(hidden=16, batch_size=32), seed=0)
    assert "charts/values_clipped" not in plain.update(batch), "off by default"


def test_a_run_saved_before_value_clipping_keeps_its_unclipped_values(tmp_path) -> None:
    import json

    from dip_core.run.config import TrainConfig, load_config, save_config

    save_config(TrainConfig(), tmp_path)
    assert load_config(tmp_path).sac.value_clip is True  # the default now
    path = tmp_path / "config.json"
    saved = json.loads(path.read_text())
    del saved["config"]["sac"]["value_clip"]  # as a run folder written before the field
    path.write_text(json.dumps(saved))
    assert load_config(tmp_path).sac.value_clip is False, "a resumed old run trains as it did"
