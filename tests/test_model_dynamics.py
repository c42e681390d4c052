"""DynamicsEnsemble: batched members, fitting quality, prediction modes, refits, saving, bad input."""

import numpy as np
import pytest
import torch

from marl_lookahead.envs.toy import CookPurchaser, TwoVariable
from marl_lookahead.model import ActionSpec, DynamicsEnsemble, EnvSignature, ReplayBuffer
from marl_lookahead.model.layers import EnsembleMLP, GaussianEnsemble, gaussian_nll
from stubs import GatherEnv, fitted


def _held_out(env, steps=1000, seed=7):
    buffer = ReplayBuffer.for_env(env, steps)
    buffer.collect(type(env)(), steps=steps, seed=seed)
    return buffer.all()


def test_one_batched_forward_equals_each_member_alone():
    generator = torch.Generator().manual_seed(0)
    mlp = EnsembleMLP(3, 5, 4, (8, 8), generator)
    x = torch.randn(3, 10, 5)
    out = mlp(x)
    for e in range(3):
        h = x[e]
        for i, layer in enumerate(mlp.layers):
            h = h @ layer.weight[e] + layer.bias[e]
            h = torch.nn.functional.silu(h) if i < len(mlp.layers) - 1 else h
        torch.testing.assert_close(out[e], h)
    subset = torch.tensor([2, 0])
    torch.testing.assert_close(mlp(x[subset], subset), out[subset])
    assert all(p.shape[0] == 3 for p in mlp.parameters())


def test_log_variance_stays_inside_the_learned_bounds():
    gaussian = GaussianEnsemble(2, 3, 4, (16,), torch.Generator().manual_seed(0))
    with torch.no_grad():
        gaussian.mlp.layers[-1].bias.mul_(0).add_(1e4)
    _, high = gaussian(torch.randn(2, 6, 3))
    with torch.no_grad():
        gaussian.mlp.layers[-1].bias.mul_(-1)
    _, low = gaussian(torch.randn(2, 6, 3))
    assert bool((high <= gaussian.max_logvar + 1e-3).all()) and bool((low >= gaussian.min_logvar - 1e-3).all())


def test_gaussian_nll_is_eq_16_and_beta_only_reweights_it():
    mean, logvar, target = torch.randn(2, 5, 3), torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    by_hand = 0.5 * ((target - mean) ** 2 / logvar.exp() + logvar).sum(-1).mean(-1)
    torch.testing.assert_close(gaussian_nll(mean, logvar, target), by_hand)
    weighted = 0.5 * ((target - mean) ** 2 / logvar.exp() + logvar) * (0.5 * logvar).exp()
    torch.testing.assert_close(gaussian_nll(mean, logvar, target, beta=0.5), weighted.sum(-1).mean(-1))
    for beta in (0.0, 0.5):  # the optimum (mean = target, variance = squared error) is the same
        mu = target.clone().requires_grad_()
        lv = ((target - mean) ** 2).log().requires_grad_()
        gaussian_nll(mu, lv, target, beta=beta).sum().backward()
        assert float(mu.grad.abs().max()) == 0.0
        lv_at_error = lv.detach().clone().requires_grad_()
        gaussian_nll(mean, lv_at_error, target, beta=beta).sum().backward()
        assert float(lv_at_error.grad.abs().max()) < 1e-6


def test_fit_learns_the_stub_dynamics_and_the_nll_decreases():
    env, buffer, dyn, report = fitted("gather")
    assert report.state_mse < 1e-3 and report.reward_r2 > 0.95
    assert report.holdout_loss[-1] < report.holdout_loss[0] - 5
    assert report.train_loss[-1] < report.train_loss[0]
    assert len(report.elites) == 3 and len(report.holdout_mse) == 4
    assert report.termination_accuracy is None and report.projection is None
    data = _held_out(env)
    next_states, rewards, disagreement = dyn.predict(data.state, data.actions, sample=False)
    assert next_states.shape == data.next_state.shape and rewards.shape == disagreement.shape == (len(data),)
    scale = data.next_state.std(0)
    assert np.mean(((next_states - data.next_state) / scale) ** 2) < 1e-3
    assert np.corrcoef(rewards, data.reward)[0, 1] > 0.97
    assert np.all(disagreement >= 0) and np.mean(disagreement) < 0.1


def test_learned_termination_matches_the_hidden_rule():
    env, buffer, dyn, report = fitted("linear")
    assert dyn.learns_termination and report.termination_accuracy > 0.98
    data = _held_out(env, steps=3000)
    predicted = dyn.is_terminal(torch.as_tensor(data.next_state)).numpy()
    recall = (predicted & data.terminated).sum() / data.terminated.sum()
    assert (predicted == data.terminated).mean() > 0.98 and recall > 0.5


def test_predict_modes_and_array_types():
    env, buffer, dyn, _ = fitted("gather")
    data = buffer.sample(64, rng=0)
    states, actions = torch.as_tensor(data.state), {a: torch.as_tensor(v) for a, v in data.actions.items()}
    mean_t = dyn.predict(states, actions, sample=False)
    mean_np = dyn.predict(data.state, data.actions, sample=False)
    assert isinstance(mean_t[0], torch.Tensor) and isinstance(mean_np[0], np.ndarray)
    np.testing.assert_allclose(mean_t[0].numpy(), mean_np[0], rtol=1e-6)
    first = dyn.predict(states, actions, sample=True, generator=torch.Generator().manual_seed(5))
    again = dyn.predict(states, actions, sample=True, generator=torch.Generator().manual_seed(5))
    other = dyn.predict(states, actions, sample=True, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(first[0], again[0])
    assert not torch.equal(first[0], other[0])
    torch.testing.assert_close(first[2], mean_t[2])  # disagreement does not depend on sampling


def test_fit_is_deterministic_for_a_seed_and_refits_are_bounded():
    env = GatherEnv()
    buffer = ReplayBuffer.for_env(env, 2000)
    buffer.collect(env, steps=600, seed=1)
    make = lambda: DynamicsEnsemble.for_env(env, members=3, elites=2, hidden=(16,), seed=4)  # noqa: E731
    a, b = make(), make()
    ra, rb = a.fit(buffer, max_epochs=3), b.fit(buffer, max_epochs=3)
    assert ra.holdout_loss == rb.holdout_loss and ra.elites == rb.elites
    for pa, pb in zip(a.net.parameters(), b.net.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    before = [p.detach().clone() for p in a.net.gaussian.parameters()]
    buffer.collect(env, steps=200, seed=2)
    refit = a.fit(buffer, max_steps=7)
    assert refit.steps == 7 and refit.epochs == 3  # 720 training rows: 3 minibatches per epoch
    assert any(not torch.equal(p, q) for p, q in zip(before, a.net.gaussian.parameters()))  # continued, not restarted
    assert refit.holdout_loss[0] < ra.holdout_loss[0]


def test_save_and_load_round_trip_with_weights_only(tmp_path):
    env, buffer, dyn, _ = fitted("linear")  # has termination classifiers and a projection net
    path = tmp_path / "dyn.pt"
    dyn.save(path)
    state = torch.load(path, weights_only=True)
    assert state["config"]["members"] == 4 and state["projection"] is not None
    loaded = DynamicsEnsemble.load(path)
    data = buffer.sample(32, rng=1)
    for sample in (False, True):
        expected = dyn.predict(data.state, data.actions, sample, torch.Generator().manual_seed(0))
        got = loaded.predict(data.state, data.actions, sample, torch.Generator().manual_seed(0))
        for x, y in zip(expected, got):
            np.testing.assert_array_equal(x, y)
    states = torch.as_tensor(data.next_state)
    torch.testing.assert_close(loaded.is_terminal(states), dyn.is_terminal(states))
    for agent, obs in dyn.projection.predict(states).items():
        torch.testing.assert_close(loaded.projection.predict(states)[agent], obs)
    assert loaded.generator.get_state().equal(dyn.generator.get_state())
    fresh = DynamicsEnsemble.for_env(env, members=3, elites=2, hidden=(16,))
    with pytest.raises(ValueError, match="state was saved with config"):
        fresh.load_state_dict(state)


def test_discrete_and_constant_state_toy_games_are_modelled():
    for env, n in ((TwoVariable(), 300), (CookPurchaser(), 300)):
        buffer = ReplayBuffer.for_env(env, n)
        buffer.collect(env, steps=n, seed=0)
        dyn = DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(32, 32), seed=0)
        report = dyn.fit(buffer, max_epochs=60, batch_size=32)
        assert report.reward_r2 > 0.8, (type(env).__name__, report.reward_r2)
        data = buffer.all()
        next_states, _, _ = dyn.predict(data.state, data.actions, sample=False)
        np.testing.assert_allclose(next_states, data.next_state, atol=1e-4)  # constant state
        assert dyn.is_terminal(torch.as_tensor(data.next_state)).all()


def test_bad_input_is_reported_clearly():
    env, buffer, dyn, _ = fitted("gather")
    with pytest.raises(RuntimeError, match="not fitted yet; call fit"):
        DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(8,)).predict(np.zeros((1, 4)), {})
    with pytest.raises(ValueError, match="replay buffer is empty"):
        DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(8,)).fit(ReplayBuffer.for_env(env, 10))
    other = ReplayBuffer.for_env(TwoVariable(), 10)
    with pytest.raises(
        ValueError, match="the buffer does not match the dynamics ensemble: state_dim is 1 there but 4 here"
    ):
        dyn.fit(other)
    states = np.zeros((3, 4))
    with pytest.raises(ValueError, match=r"actions\['agent_1'\] must have shape \(3, 1\), got \(3, 2\)"):
        dyn.predict(states, {"agent_0": np.zeros((3, 2)), "agent_1": np.zeros((3, 2))})
    with pytest.raises(ValueError, match=r"missing \['agent_1'\]"):
        dyn.predict(states, {"agent_0": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="contains NaN or inf"):
        dyn.predict(states, {"agent_0": np.full((3, 2), np.nan), "agent_1": np.zeros((3, 1))})
    with pytest.raises(ValueError, match=r"states must have shape \(B, 4\)"):
        dyn.predict(np.zeros((3, 5)), {"agent_0": np.zeros((3, 2)), "agent_1": np.zeros((3, 1))})
    with pytest.raises(ValueError, match=r"elites must be an integer in \[1, members=2\]"):
        DynamicsEnsemble(EnvSignature.from_env(env), members=2, elites=3)
    with pytest.raises(ValueError, match="holdout must be a fraction"):
        dyn.fit(buffer, holdout=1.5)
    with pytest.raises(RuntimeError, match="no termination classifiers"):
        dyn.is_terminal(torch.zeros(2, 4))
    toy = DynamicsEnsemble.for_env(CookPurchaser(), members=1, elites=1, hidden=(4,))
    toy_buffer = ReplayBuffer.for_env(CookPurchaser(), 10)
    toy_buffer.collect(CookPurchaser(), steps=10, seed=0)
    toy.fit(toy_buffer, max_epochs=1)
    with pytest.raises(ValueError, match=r"must be integers in \[0, 3\), got \[3\]"):
        toy.predict(np.ones((2, 1)), {"agent_0": np.array([0, 3]), "agent_1": np.array([1, 1])})


def test_discrete_joint_actions_enter_the_model_one_hot():
    signature = EnvSignature.from_env(CookPurchaser())
    assert [spec.kind for spec in signature.actions] == ["discrete", "discrete"]
    assert signature.action_input_dim == 6
    actions = {"agent_0": np.array([0, 2, 1]), "agent_1": np.array([1, 1, 0])}
    expected = torch.tensor([[1, 0, 0, 0, 1, 0], [0, 0, 1, 0, 1, 0], [0, 1, 0, 1, 0, 0]], dtype=torch.float32)
    assert torch.equal(signature.encode_actions(actions, 3), expected)
    shifted = EnvSignature(("a",), 1, (1,), (ActionSpec("discrete", 3, start=-1),))
    one_hot = torch.tensor([[1.0, 0, 0], [0, 0, 1]])
    assert torch.equal(shifted.encode_actions({"a": np.array([-1, 1])}, 2), one_hot)
    toy = DynamicsEnsemble.for_env(CookPurchaser(), members=2, elites=1, hidden=(4,))
    toy_buffer = ReplayBuffer.for_env(CookPurchaser(), 20)
    toy_buffer.collect(CookPurchaser(), steps=20, seed=0)
    toy.fit(toy_buffer, max_epochs=1)
    states = np.zeros((3, 1), np.float32)
    by_hand = toy.step(torch.as_tensor(states), expected, sample=False)
    for cast in (np.int64, np.int32, np.float32):  # (B,) integer-valued actions of any dtype, and (B, 1)
        for shape in ((3,), (3, 1)):
            given = {agent: value.astype(cast).reshape(shape) for agent, value in actions.items()}
            next_states, rewards, _ = toy.predict(states, given, sample=False)
            np.testing.assert_array_equal(rewards, by_hand.rewards.numpy())
            np.testing.assert_array_equal(next_states, by_hand.next_states.numpy())
