"""Reward model: ranks demo over random segments, ensemble disagreement, L2 penalty on rewards."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dip_core.learner.mixing import learned_reward, relabel, sample_mixed
from dip_core.learner.replay import DemoBuffer
from dip_core.reward.model import PreferencePairs, RewardConfig, RewardModel, train_reward

torch.set_num_threads(1)
D, A, L = 8, 6, 10
RULE = np.random.default_rng(123).normal(size=(D, A))  # good action = argmax(z @ RULE)


def segments(n: int, good: bool, rng: np.random.Generator, scale: float = 1.0):
    emb = (rng.normal(size=(n, L, D)) * scale).astype(np.float32)
    act = rng.integers(0, A, size=(n, L))
    if good:  # demos follow the rule 90% of the time
        follow = rng.random((n, L)) < 0.9
        act = np.where(follow, (emb @ RULE).argmax(-1), act)
    return emb, act.astype(np.int64)


def demo_vs_random(n: int, rng: np.random.Generator, scale: float = 1.0) -> PreferencePairs:
    demo, rand = segments(n, True, rng, scale), segments(n, False, rng, scale)
    left_is_demo = rng.random(n) < 0.5
    pick = left_is_demo[:, None, None]
    return PreferencePairs(
        left_emb=np.where(pick, demo[0], rand[0]),
        left_act=np.where(pick[..., 0], demo[1], rand[1]),
        right_emb=np.where(pick, rand[0], demo[0]),
        right_act=np.where(pick[..., 0], rand[1], demo[1]),
        target=left_is_demo.astype(np.float32),
        weight=np.ones(n, np.float32),
    )


CFG = RewardConfig(hidden=64, ensemble_size=3, max_iters=600, eval_every=25, batch_size=64)


@pytest.fixture(scope="module")
def trained() -> tuple[RewardModel, object]:
    data = demo_vs_random(500, np.random.default_rng(0))
    model = RewardModel(D, A, CFG, seed=0)
    report = train_reward(model, data, CFG, np.random.default_rng(1), holdout_fraction=0.2)
    return model, report


def test_ranks_demo_over_random(trained) -> None:
    model, report = trained
    assert report.n_holdout == 100 and report.iterations > 0
    assert report.holdout_accuracy > 0.9, report
    fresh = demo_vs_random(200, np.random.default_rng(7))
    diff = model.segment_returns(fresh.left_emb, fresh.left_act) - model.segment_returns(
        fresh.right_emb, fresh.right_act
    )
    assert float(((diff > 0).numpy() == (fresh.target > 0.5)).mean()) > 0.9
    # normalised per-step reward has unit scale over the training transitions
    z = torch.from_numpy(fresh.left_emb.reshape(-1, D))
    r = model.reward(z, torch.from_numpy(fresh.left_act.reshape(-1)))
    assert 0.5 < float(r.std()) < 2.0 and abs(float(r.mean())) < 0.5


def test_disagreement_larger_off_distribution(trained) -> None:
    model, _ = trained
    near = demo_vs_random(200, np.random.default_rng(8))
    far = demo_vs_random(200, np.random.default_rng(8), scale=6.0)
    with torch.no_grad():
        d_near = model.disagreement(near.left_emb, near.left_act, near.right_emb, near.right_act)
        d_far = model.disagreement(far.left_emb, far.left_act, far.right_emb, far.right_act)
    assert float(d_far.mean()) > 2 * float(d_near.mean())


def test_pessimism_takes_the_members_disagreement_off_the_reward(trained) -> None:
    model, _ = trained
    cautious = RewardModel(D, A, CFG.model_copy(update={"pessimism": 1.0}), seed=0)
    cautious.load_state_dict(model.state_dict())
    cuts = []
    for scale in (1.0, 6.0):
        emb, act = segments(200, False, np.random.default_rng(9), scale)
        z, a = torch.from_numpy(emb.reshape(-1, D)), torch.from_numpy(act.reshape(-1))
        spread = model.raw_members(z, a).std(0) / model.norm_std
        assert torch.allclose(cautious.reward(z, a), model.reward(z, a) - spread, atol=1e-5)
        cuts.append(float((model.reward(z, a) - cautious.reward(z, a)).mean()))
    # off the data the members disagree more, so the reward drops more there
    assert 0 < cuts[0] and 2 * cuts[0] < cuts[1], cuts


def test_l2_penalty_bounds_reward_magnitude() -> None:
    data = demo_vs_random(300, np.random.default_rng(2))
    peak = {}
    for l2 in (0.0, 1.0):
        cfg = CFG.model_copy(update={"reward_l2": l2, "ensemble_size": 1, "normalise": False})
        model = RewardModel(D, A, cfg, seed=0)
        train_reward(model, data, cfg, np.random.default_rng(3), holdout_fraction=0.0)
        with torch.no_grad():
            raw = model.raw_members(
                torch.from_numpy(data.left_emb), torch.from_numpy(data.left_act)
            )
        peak[l2] = float(raw.abs().max())
    assert peak[1.0] < 0.5 * peak[0.0], peak


def test_soft_targets_and_relabel_hook(trained) -> None:
    model, _ = trained
    ties = demo_vs_random(40, np.random.default_rng(4))
    ties = PreferencePairs(
        ties.left_emb,
        ties.left_act,
        ties.left_emb,
        ties.left_act,
        np.full(40, 0.5, np.float32),
        np.ones(40, np.float32),
    )
    report = train_reward(RewardModel(D, A, CFG, seed=1), ties, CFG, np.random.default_rng(5))
    assert np.isnan(report.train_accuracy) and report.train_loss == pytest.approx(np.log(2), 1e-3)
    emb, act = segments(3, True, np.random.default_rng(6))
    demos = DemoBuffer.from_episodes([e for e in emb], [a[:-1] for a in act])
    batch = relabel(
        sample_mixed(None, demos, 32, 1.0, np.random.default_rng(0)), learned_reward(model)
    )
    with torch.no_grad():  # the ensemble mean of the net on (z, one-hot a), standardised
        x = torch.cat([batch.z, torch.nn.functional.one_hot(batch.a, A).float()], -1)
        expect = (model.net(x).mean(0).squeeze(-1) - model.norm_mean) / model.norm_std
    assert model.norm_std != 1.0  # the fit set a normaliser: a reward without it would differ
    torch.testing.assert_close(batch.r, expect)
    with pytest.raises(ValueError, match="right_act"):
        PreferencePairs(emb, act, emb, act[:2], np.ones(3, np.float32), np.ones(3, np.float32))


def test_reward_view_reads_only_the_patches_in_its_windows() -> None:
    from dip_core.encoding.autoencoder import AEConfig, PatchEncoder
    from dip_core.reward.model import PatchWindow

    ae = AEConfig(patch_latent=3, num_filters=4)
    encoder = PatchEncoder(ae)
    view = (PatchWindow(rows=(2, 5), cols=(3, 6)), PatchWindow(rows=(7, 9), cols=(0, 9)))
    cfg = RewardConfig(hidden=8, ensemble_size=2, view=view)
    grid = (ae.patches, ae.patch_latent)
    model = RewardModel(ae.embedding_dim, A, cfg, seed=0, patch_grid=grid)
    assert model.input_index.numel() == (9 + 18) * 3
    frames = torch.zeros(1, 64, 64, 3, dtype=torch.uint8)
    act = torch.zeros(1, dtype=torch.int64)

    def reward_with(row: int, col: int) -> float:
        changed = frames.clone()
        changed[0, 7 * row : 7 * row + 7, 7 * col : 7 * col + 7] = 255  # one 7-px patch
        with torch.no_grad():
            return float(model.reward(encoder(changed), act)) - float(model.reward(z0, act))

    with torch.no_grad():
        z0 = encoder(frames)
    assert reward_with(0, 0) == 0.0 and reward_with(3, 8) == 0.0  # outside the view
    assert reward_with(3, 4) != 0.0 and reward_with(8, 1) != 0.0  # the player's patch, inventory
    with pytest.raises(ValueError, match="needs a patch encoder"):
        RewardModel(ae.embedding_dim, A, cfg, seed=0)
    with pytest.raises(ValueError, match=r"patch \(row 9, column 0\) is outside"):
        RewardModel(ae.embedding_dim, A, cfg.model_copy(update={"view": (
            PatchWindow(rows=(9, 10), cols=(0, 1)),)}), seed=0, patch_grid=grid)  # fmt: skip
    with pytest.raises(ValueError, match="0 <= start < stop"):
        PatchWindow(rows=(3, 3), cols=(0, 1))

    # A fit builds its pairs' inputs once: the view's dims (cut with numpy), then the actions
    from dip_core.reward.model import _Tensors

    rng = np.random.default_rng(0)
    emb = rng.standard_normal((5, L, ae.embedding_dim), dtype=np.float32)
    act = rng.integers(0, A, (5, L))
    pairs = PreferencePairs(emb, act, emb[::-1].copy(), act, np.ones(5, np.float32),
                            np.ones(5, np.float32))  # fmt: skip
    rows = np.array([3, 0])
    cut = _Tensors.of(pairs, rows, model)
    for got, side in ((cut.left, emb), (cut.right, emb[::-1].copy())):
        want = model.inputs(torch.from_numpy(side[rows]), torch.from_numpy(act[rows]))
        assert torch.equal(got, want)
        assert torch.equal(got[..., : model.input_index.numel()],
                           model.view(torch.from_numpy(side))[rows])  # fmt: skip


def test_a_fixed_holdout_is_never_trained_on_and_early_stopping_fires() -> None:
    data = demo_vs_random(200, np.random.default_rng(3))
    hold = np.zeros(200, bool)
    hold[:40] = True
    # flip the held-out labels: a model that trained on them could not rank them all wrong
    flipped = PreferencePairs(**{**data.__dict__, "target": np.where(hold, 1 - data.target,
                                                                      data.target)})  # fmt: skip
    no_stop = RewardConfig(hidden=32, ensemble_size=2, max_iters=400, eval_every=1000)
    report = train_reward(RewardModel(D, A, no_stop, seed=0), flipped, no_stop,
                          np.random.default_rng(0), holdout=hold)  # fmt: skip
    assert report.n_holdout == 40 and report.n_train == 160
    assert report.holdout_accuracy < 0.2  # learned the rule, not the flipped held-out pairs
    stop = no_stop.model_copy(update={"eval_every": 25, "patience": 2})
    report = train_reward(RewardModel(D, A, stop, seed=0), flipped, stop,
                          np.random.default_rng(0), holdout=hold)  # fmt: skip
    assert report.stopped_early and report.iterations < 400  # held-out loss rises: it stops


def test_a_state_only_reward_ignores_the_action() -> None:
    z = torch.randn(5, 4)
    state_only = RewardModel(4, 3, RewardConfig(hidden=8, actions=False), seed=0)
    np.testing.assert_array_equal(
        state_only.reward(z, torch.zeros(5, dtype=torch.int64)),
        state_only.reward(z, torch.full((5,), 2, dtype=torch.int64)),
    )
    with_actions = RewardModel(4, 3, RewardConfig(hidden=8), seed=0)
    assert not torch.equal(
        with_actions.reward(z, torch.zeros(5, dtype=torch.int64)),
        with_actions.reward(z, torch.full((5,), 2, dtype=torch.int64)),
    )


def test_a_run_saved_before_positive_unlabelled_labels_keeps_the_papers_auto_labels(tmp_path):
    import json

    from dip_core.run.config import TrainConfig, load_config, save_config

    save_config(TrainConfig(), tmp_path)
    assert load_config(tmp_path).reward.pu_prior == 0.5  # the default now
    path = tmp_path / "config.json"
    saved = json.loads(path.read_text())
    del saved["config"]["reward"]["pu_prior"]  # as a run folder written before the field
    path.write_text(json.dumps(saved))
    assert load_config(tmp_path).reward.pu_prior == 0.0, "a resumed old run trains as it did"


def _style_cue_gap(prior: float, mode: str = "nnpu") -> float:
    """Demo segments carry a style cue (feature 1) that no agent segment has; half the agent
    segments do the task (feature 0) as the demos do. Fit on auto pairs; return the demos' lead
    over the good agent segments, in units of the good ones' lead over the bad ones (what the
    task is worth)."""
    rng = np.random.default_rng(0)
    n, length, dim = 1000, 5, 6
    demo = rng.normal(size=(n, length, dim)).astype(np.float32)
    demo[..., 0] += 2.0
    demo[..., 1] += 1.0
    agent = rng.normal(size=(n, length, dim)).astype(np.float32)
    good = rng.random(n) < 0.5
    agent[good, :, 0] += 2.0
    act = np.zeros((n, length), np.int64)
    pairs = PreferencePairs(demo, act, agent, act, np.ones(n, np.float32), np.ones(n, np.float32))
    cfg = RewardConfig(pu_prior=prior, pu_mode=mode, max_iters=1500, normalise=False, reward_l2=0.1)
    model = RewardModel(dim, 2, cfg, seed=0)
    train_reward(model, pairs, auto=np.ones(n, bool))
    r_demo = model.segment_returns(demo, act).numpy()
    r_agent = model.segment_returns(agent, act).numpy()
    return float(
        (r_demo.mean() - r_agent[good].mean()) / (r_agent[good].mean() - r_agent[~good].mean())
    )


def test_pu_auto_labels_stop_pushing_demo_like_agent_segments_below_the_demos():
    """With "demo better" on every auto pair the fit prices the good agent segments far below
    the demos; the PU loss leaves them closer."""
    paper, pu = _style_cue_gap(0.0), _style_cue_gap(0.5)
    assert pu < 0.9 * paper, (paper, pu)  # seed 0: 1.03 against 1.24


def test_reliable_pu_mode_leaves_the_most_demo_like_agent_segments_unpushed():
    """``pu_mode="reliable"`` trains only on the auto pairs the model separates best: the good
    agent segments, the closest to the demos, are spared, and the style cue is worth less
    than the task."""
    paper, reliable = _style_cue_gap(0.0), _style_cue_gap(0.5, "reliable")
    assert reliable < 0.8 * paper, (paper, reliable)


def test_reliable_weights_skip_the_prior_share_of_auto_pairs_with_the_smallest_margins():
    from dip_core.reward.model import _reliable

    left = torch.tensor([[5.0, 1.0, 3.0, 0.0, 2.0]])  # demo side on the left but for pair 3
    right = torch.tensor([[0.0, 0.5, 0.0, 4.0, 0.0]])
    target = torch.tensor([[1.0, 1.0, 1.0, 0.0, 1.0]])
    auto = torch.tensor([[True, True, True, True, False]])  # pair 4: a person's label
    w = _reliable(left, right, target, auto, 0.5)
    # margins demo-agent: 5, 0.5, 3, 4 over the auto pairs: the two smallest (0.5, 3) skip
    assert w.tolist() == [[1.0, 0.0, 0.0, 1.0, 1.0]]


def test_treechop_reward_view_reads_no_inventory_count() -> None:
    """Two frames that differ only in the wood count: the default reward view gives the model
    the same input for both, so it cannot pay for holding a count."""
    from dip_core.encoding.autoencoder import FrozenEncoder, make_encoder
    from dip_core.envs.treechop.env import TreeChopEnv
    from dip_core.run.config import TrainConfig

    env = TreeChopEnv(worlds="fixed")
    env.reset(seed=0)
    for obj in list(env._world.objects):  # nothing that moves between the two frames
        if obj is not env._player:
            env._world.remove(obj)
    two, *_ = env.step(0)
    env._player.inventory["wood"] = 3
    three, *_ = env.step(0)
    assert not np.array_equal(two, three)
    cfg = TrainConfig()
    torch.manual_seed(0)
    encoder = FrozenEncoder(make_encoder(cfg.ae), cfg.ae)
    z = torch.from_numpy(encoder.encode(np.stack([two, three])))
    model = RewardModel(z.shape[1], A, cfg.reward, seed=0, patch_grid=encoder.patch_grid)
    assert not torch.equal(z[0], z[1]), "the embedding shows the count"
    assert torch.equal(model.view(z[:1]), model.view(z[1:])), "the reward's view does not"
