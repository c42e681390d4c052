"""The two-hot reward head of DynamicsEnsemble on a sparse reward, and that the default Gaussian head
is unchanged."""

import math

import numpy as np
import pytest
import torch

from marl_lookahead.algos.lookahead_config import TwinConfig
from marl_lookahead.algos.twin import LearnedTwin
from marl_lookahead.model import ActionSpec, DynamicsEnsemble, EnvSignature, ReplayBuffer
from marl_lookahead.model.layers import TwoHotEnsemble, symexp, symlog

THRESHOLD, STEP = 0.5, 0.2
MOVES = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], np.float64) * STEP
SIGNATURE = EnvSignature(("a0", "a1"), 2, (2, 2), (ActionSpec("discrete", 5), ActionSpec("discrete", 5)))


def sparse_buffer(n: int, seed: int) -> ReplayBuffer:
    """A 2-D state moved by ``a0`` (stay, +-x, +-y) and ``a1`` (its y part only); reward 1 exactly when
    x crosses THRESHOLD upwards (about 4% of the rows), else 0, like a goal."""
    rng = np.random.default_rng(seed)
    s = np.stack([rng.uniform(THRESHOLD - 0.7, THRESHOLD + 0.3, n), rng.uniform(-1, 1, n)], 1)
    a0, a1 = rng.integers(0, 5, n), rng.integers(0, 5, n)
    s_next = s + MOVES[a0] + MOVES[a1] * [0, 1] + rng.normal(0, 0.002, (n, 2))
    reward = ((s[:, 0] < THRESHOLD) & (s_next[:, 0] >= THRESHOLD)).astype(np.float32)
    buffer = ReplayBuffer(SIGNATURE, n)
    flags = np.zeros(n, bool)
    obs, next_obs = {"a0": s, "a1": s}, {"a0": s_next, "a1": s_next}
    buffer.add_batch(s, obs, {"a0": a0, "a1": a1}, reward, s_next, next_obs, flags, flags)
    return buffer


def _fit(reward_head: str, buffer: ReplayBuffer, **kwargs):
    dyn = DynamicsEnsemble(SIGNATURE, members=3, elites=2, hidden=(64, 64), lr=3e-3, reward_head=reward_head)
    return dyn, dyn.fit(buffer, max_epochs=30, batch_size=64, **kwargs)


@pytest.fixture(scope="module")
def sparse():
    """(train buffer, held-out transitions, {head: (ensemble, report)})."""
    train, test = sparse_buffer(2000, 0), sparse_buffer(4000, 1).all()
    return train, test, {head: _fit(head, train) for head in ("gaussian", "twohot")}


def test_two_hot_head_predicts_held_out_goals_where_the_gaussian_collapses(sparse):
    train, test, fitted = sparse
    assert 0.02 < train.all().reward.mean() < 0.05 and 0.02 < test.reward.mean() < 0.05
    scoring = test.reward > 0
    predicted = {}
    for head, (dyn, _) in fitted.items():
        _, rewards, _ = dyn.predict(test.state, test.actions, sample=False)
        predicted[head] = rewards[scoring].mean(), rewards[~scoring].mean()
    # measured: gaussian 0.23 on scoring rows (it stays near the 4% base rate), twohot 0.79 and 0.006
    assert predicted["gaussian"][0] < 0.4, predicted
    assert predicted["twohot"][0] > 0.5 and abs(predicted["twohot"][1]) < 0.1, predicted
    gaussian, twohot = fitted["gaussian"][1], fitted["twohot"][1]
    assert gaussian.reward_nonzero_rows > 0 and twohot.reward_nonzero_rows > 0  # of the 200 holdout rows
    assert gaussian.reward_nonzero_recall < 0.5 < twohot.reward_nonzero_recall
    assert twohot.reward_nonzero_mean > 0.5 and abs(twohot.reward_zero_mean) < 0.1
    assert twohot.reward_r2 > gaussian.reward_r2
    dyn = fitted["twohot"][0]
    _, sampled, _ = dyn.predict(test.state, test.actions, generator=torch.Generator().manual_seed(0))
    assert sampled[scoring].mean() > 0.5  # sampling picks one elite's expected reward per row


def test_two_hot_encoding_and_prediction_invert_each_other():
    head = TwoHotEnsemble(2, 3, (4,), torch.Generator().manual_seed(0))
    rewards = torch.tensor([0.0, 1.0, -1.0, 0.37, 250.0, -3e9])
    target = head.two_hot(rewards)
    assert torch.allclose(target.sum(1), torch.ones(6)) and int((target > 0).sum(1).max()) <= 2
    torch.testing.assert_close(symexp((target * head.bins).sum(1)[:5]), rewards[:5], rtol=1e-4, atol=1e-6)
    assert float(symlog(symexp((target * head.bins).sum(1)))[-1]) == -20.0  # clipped to the outer bin
    logits = torch.log(target.clamp_min(1e-30))
    torch.testing.assert_close(head.expected(logits)[:5], rewards[:5], rtol=1e-4, atol=1e-6)
    assert torch.equal(head(torch.randn(2, 5, 3)), torch.zeros(2, 5, 255))  # unfitted: reward 0


# predict() of the code before reward_head existed, for this fit (see test below)
BEFORE_MEAN_REWARDS = [
    0.00741687,
    0.02699095,
    -0.02315918,
    -0.00038035,
    0.00946188,
    0.00933525,
    0.00359726,
    -0.03677342,
]
BEFORE_SAMPLED_REWARDS = [
    0.23525828,
    0.07810241,
    0.29364112,
    -0.15501434,
    0.04305523,
    0.05613469,
    0.40866035,
    -0.15781175,
]
BEFORE_MEAN_X = [
    0.42071095,
    0.05575999,
    -0.1541497,
    -0.19665033,
    0.61245948,
    0.69697732,
    0.39127603,
    0.5296703,
]
BEFORE_DISAGREEMENT = [
    0.15292947,
    0.10268302,
    0.05074013,
    0.17174383,
    0.03586119,
    0.1566842,
    0.11245365,
    0.08252745,
]


def test_default_head_predicts_as_before_and_loads_old_state_dicts():
    buffer = sparse_buffer(300, 0)
    dyn = DynamicsEnsemble(SIGNATURE, members=3, elites=2, hidden=(8,), termination_hidden=(4,), seed=3)
    report = dyn.fit(buffer, max_epochs=2, batch_size=64)
    np.testing.assert_allclose(report.holdout_loss, [3.84344220, 3.77976632, 3.71903682], rtol=1e-6)
    data = buffer.get(np.arange(8))
    mean = dyn.predict(data.state, data.actions, sample=False)
    sampled = dyn.predict(data.state, data.actions, sample=True, generator=torch.Generator().manual_seed(1))
    for got, expected in (
        (mean[1], BEFORE_MEAN_REWARDS),
        (sampled[1], BEFORE_SAMPLED_REWARDS),
        (mean[0][:, 0], BEFORE_MEAN_X),
        (mean[2], BEFORE_DISAGREEMENT),
    ):
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    state = dyn.state_dict()
    assert all(not key.startswith("reward.") for key in state["net"])
    del state["config"]["reward_head"]  # as saved before the argument existed
    old = DynamicsEnsemble.from_state_dict(state)
    for x, y in zip(old.predict(data.state, data.actions, sample=False), mean):
        np.testing.assert_array_equal(x, y)


def test_two_hot_save_load_and_incremental_refit(tmp_path, sparse):
    train, test, fitted = sparse
    dyn = fitted["twohot"][0]
    dyn.save(tmp_path / "dyn.pt")
    state = torch.load(tmp_path / "dyn.pt", weights_only=True)
    assert state["config"]["reward_head"] == "twohot" and any(k.startswith("reward.") for k in state["net"])
    loaded = DynamicsEnsemble.load(tmp_path / "dyn.pt")
    data = sparse_buffer(64, 2).all()
    for sample in (False, True):
        expected = dyn.predict(data.state, data.actions, sample, torch.Generator().manual_seed(0))
        got = loaded.predict(data.state, data.actions, sample, torch.Generator().manual_seed(0))
        for x, y in zip(expected, got):
            np.testing.assert_array_equal(x, y)
    more = sparse_buffer(2200, 0)  # the same rows and 200 more
    head_before = [p.detach().clone() for p in loaded.net.reward.parameters()]
    twin = DynamicsEnsemble.load(tmp_path / "dyn.pt")
    refits = [model.fit(more, max_steps=5, batch_size=64) for model in (loaded, twin)]
    assert refits[0].steps == 5 and refits[0].reward_nonzero_recall == refits[1].reward_nonzero_recall
    assert any(not torch.equal(p, q) for p, q in zip(head_before, loaded.net.reward.parameters()))
    assert refits[0].reward_nonzero_mean > 0.5  # continued from the fitted head, not restarted


def test_reward_head_reaches_the_ensemble_through_lookahead_config():
    kwargs = {"members": 2, "elites": 1, "hidden": [8], "termination_hidden": [4], "reward_head": "twohot"}
    twin = LearnedTwin("toy/CookPurchaser-v0", {}, 0, 8, TwinConfig(model_kwargs=kwargs))
    dynamics = twin.dynamics
    assert dynamics.config["reward_head"] == "twohot" and dynamics.net.reward is not None


def test_bad_reward_head_is_reported_clearly():
    allowed = r"use one of \('gaussian', 'twohot'\)"
    with pytest.raises(ValueError, match=rf"reward_head='symlog' is not allowed; {allowed}"):
        DynamicsEnsemble(SIGNATURE, members=2, elites=1, hidden=(8,), reward_head="symlog")


def test_reward_r2_is_nan_when_every_holdout_reward_is_the_same():
    from marl_lookahead.model.dynamics import _reward_quality

    quality = _reward_quality(torch.tensor([0.01, -0.02, 0.0]), torch.zeros(3))
    assert math.isnan(quality["reward_r2"])
    assert quality["reward_nonzero_rows"] == 0 and math.isnan(quality["reward_nonzero_mean"])
    assert quality["reward_zero_mean"] == pytest.approx(-0.01 / 3)
    assert _reward_quality(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0]))["reward_r2"] == 1.0
