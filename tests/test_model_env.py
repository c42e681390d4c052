"""BatchedModelEnv and ModelParallelEnv: API, agreement, observations, termination, containment."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

from marl_lookahead.envs.toy import CookPurchaser, TwoVariable
from marl_lookahead.model import BatchedModelEnv, DynamicsEnsemble, ModelParallelEnv, ReplayBuffer
from stubs import GatherEnv, LinearEnv, fitted


def _random_actions(env, batch, generator):
    return {
        a: torch.rand(batch, env.action_space(a).shape[0], generator=generator) * 2 - 1 for a in env.possible_agents
    }


def _copy(dyn):
    return DynamicsEnsemble.from_state_dict(dyn.state_dict())


def _toy_twin(env):
    buffer = ReplayBuffer.for_env(env, 100)
    buffer.collect(env, steps=100, seed=0)
    dyn = DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(16,), projection_hidden=(8,), seed=0)
    dyn.fit(buffer, max_epochs=5)
    return ModelParallelEnv(env, dyn, buffer, horizon=3, seed=0)


def test_twins_pass_the_pettingzoo_parallel_api_test():
    for name in ("gather", "linear"):
        env, buffer, dyn, _ = fitted(name)
        twin = ModelParallelEnv(env, dyn, buffer, horizon=7, seed=0)
        parallel_api_test(twin, num_cycles=30)
        assert twin.counts["episodes"] >= 2
    for env in (TwoVariable(), CookPurchaser()):
        parallel_api_test(_toy_twin(env), num_cycles=10)


def test_twin_has_the_real_envs_agents_and_spaces():
    env, buffer, dyn, _ = fitted("gather")
    twin = ModelParallelEnv(env, dyn, buffer)
    batched = BatchedModelEnv(env, dyn, buffer, batch_size=8)
    assert twin.possible_agents == batched.possible_agents == env.possible_agents
    assert twin.state_space is env.state_space and batched.state_space is env.state_space
    for agent in env.possible_agents:
        assert twin.observation_space(agent) is env.observation_space(agent)
        assert twin.action_space(agent) is env.action_space(agent)
        assert batched.action_space(agent) is env.action_space(agent)
    obs, _ = twin.reset(seed=0)
    assert twin.state().shape == (4,) and twin.state().dtype == np.float64
    assert obs["agent_1"].dtype == np.float64 and obs["agent_1"].shape == (3,)


def test_single_and_batched_twins_agree_for_the_same_seed():
    env, buffer, dyn, _ = fitted("gather")
    twin = ModelParallelEnv(env, dyn, buffer, horizon=4, seed=3)
    batched = BatchedModelEnv(env, dyn, buffer, horizon=4, batch_size=1, dtype=torch.float64, seed=3)
    obs, _ = twin.reset()
    batch_obs, _ = batched.reset()
    generator = torch.Generator().manual_seed(0)
    episodes = 0
    for _ in range(14):
        for agent in env.possible_agents:
            np.testing.assert_array_equal(obs[agent], batch_obs[agent][0].numpy())
        actions = _random_actions(env, 1, generator)
        obs, rewards, terms, truncs, _ = twin.step({a: v[0].numpy() for a, v in actions.items()})
        batch_obs, batch_rewards, batch_terms, batch_truncs, info = batched.step(actions)
        assert rewards["agent_0"] == pytest.approx(float(batch_rewards[0]), abs=0)
        assert terms["agent_0"] == bool(batch_terms[0]) and truncs["agent_0"] == bool(batch_truncs[0])
        np.testing.assert_array_equal(twin.state(), info["final_state"][0].numpy())
        if terms["agent_0"] or truncs["agent_0"]:
            episodes += 1
            obs, _ = twin.reset()  # the batched env restarted this row in the same step
    assert episodes >= 3


def test_batched_rows_equal_single_twins_started_from_the_same_states():
    env, buffer, dyn, _ = fitted("gather")
    starts = buffer.sample(5, rng=2).state.astype(np.float64)
    batched = BatchedModelEnv(env, dyn, buffer, horizon=10, batch_size=5, sample=False, dtype=torch.float64, seed=0)
    batched.reset(start_states=starts)
    singles = [ModelParallelEnv(env, dyn, buffer, horizon=10, sample=False) for _ in range(5)]
    for single, start in zip(singles, starts):
        single.reset(options={"state": start})
    generator = torch.Generator().manual_seed(1)
    for _ in range(3):
        actions = _random_actions(env, 5, generator)
        _, rewards, _, _, info = batched.step(actions)
        for i, single in enumerate(singles):
            _, single_rewards, _, _, _ = single.step({a: v[i].numpy() for a, v in actions.items()})
            np.testing.assert_allclose(single.state(), info["final_state"][i].numpy(), rtol=1e-5, atol=1e-6)
            assert single_rewards["agent_0"] == pytest.approx(float(rewards[i]), rel=1e-5, abs=1e-6)


def test_gathered_observations_equal_the_real_envs_given_the_true_state():
    env, buffer, dyn, _ = fitted("gather")
    real = GatherEnv()
    obs, _ = real.reset(seed=11)
    real_obs, *_ = real.step({"agent_0": np.array([0.3, -0.2], np.float32), "agent_1": np.array([0.9], np.float32)})
    twin = ModelParallelEnv(env, dyn, buffer)
    twin_obs, _ = twin.reset(options={"state": real.state()})
    for agent in env.possible_agents:
        np.testing.assert_array_equal(twin_obs[agent], real_obs[agent])
    np.testing.assert_array_equal(twin.state(), real.state())
    batched = BatchedModelEnv(env, dyn, buffer, batch_size=1, dtype=torch.float64)
    _, info = batched.reset(start_states=real.state()[None])
    _, _, _, _, info = batched.step({"agent_0": torch.zeros(1, 2), "agent_1": torch.zeros(1, 1)})
    for agent in env.possible_agents:
        np.testing.assert_array_equal(
            info["final_obs"][agent][0].numpy(), info["final_state"][0, real.INDICES[agent]].numpy()
        )


def test_termination_uses_the_envs_rule_or_the_learned_one():
    generator = torch.Generator().manual_seed(2)
    for name in ("gather", "linear"):
        env, buffer, dyn, _ = fitted(name)
        batched = BatchedModelEnv(env, dyn, buffer, horizon=15, batch_size=256, seed=0)
        batched.reset()
        terminated_total = 0
        for _ in range(15):
            _, _, terminated, truncated, info = batched.step(_random_actions(env, 256, generator))
            final = info["final_state"]
            rule = env.is_terminal(final.numpy()) if name == "gather" else dyn.is_terminal(final).numpy()
            np.testing.assert_array_equal(terminated.numpy(), rule)
            assert not bool((terminated & truncated).any())
            terminated_total += int(terminated.sum())
        assert terminated_total > 0 and batched.counts["terminated"] == terminated_total


def test_finished_rows_restart_from_recent_buffer_states():
    env, buffer, dyn, _ = fitted("gather")
    batched = BatchedModelEnv(env, dyn, buffer, horizon=3, batch_size=64, start_window=50, seed=0)
    pool = torch.as_tensor(buffer.recent_states(50))
    is_start = lambda states: (states[:, None, :] == pool[None]).all(-1).any(-1)  # noqa: E731
    _, info = batched.reset()
    assert bool(is_start(info["state"]).all())
    generator = torch.Generator().manual_seed(0)
    for step in range(1, 7):
        obs, _, terminated, truncated, info = batched.step(_random_actions(env, 64, generator))
        done = info["done"]
        assert torch.equal(done, terminated | truncated)
        assert bool(is_start(info["state"][done]).all())
        torch.testing.assert_close(obs["agent_1"], info["state"][:, [1, 2, 3]])
        if step % 3 == 0:
            assert bool(done.all())  # horizon reached
    assert batched.counts["steps"] == 6 * 64 and batched.counts["episodes"] >= 128


def _poison(dyn, value):
    """Make the ensemble's Gaussian mean ``value`` for rows whose first normalized input is > 0.3;
    returns the list the stub appends each call's (B,) mask to."""
    original, masks = dyn.net.gaussian.forward, []

    def stub(x, members=None):
        mean, logvar = original(x, members)
        bad = x[..., 0] > 0.3
        masks.append(bad.any(0))
        return torch.where(bad[..., None], torch.full_like(mean, value), mean), logvar

    dyn.net.gaussian.forward = stub
    return masks


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_predictions_never_leave_the_model(value):
    env, buffer, dyn, _ = fitted("gather")
    dyn = _copy(dyn)
    masks = _poison(dyn, value)
    batched = BatchedModelEnv(env, dyn, buffer, horizon=10, batch_size=200, seed=0)
    batched.reset()
    generator = torch.Generator().manual_seed(0)
    total = 0
    for _ in range(5):
        before = batched.state()
        obs, rewards, terminated, truncated, info = batched.step(_random_actions(env, 200, generator))
        bad = masks[-1]
        assert bad.any() and not bad.all()
        assert torch.equal(info["non_finite"], bad)
        for tensor in (
            *obs.values(),
            *info["final_obs"].values(),
            rewards,
            info["state"],
            info["final_state"],
            info["disagreement"],
        ):
            assert bool(torch.isfinite(tensor).all())
        assert bool(truncated[bad].all()) and not bool(terminated[bad].any())
        assert bool((rewards[bad] == 0).all())
        torch.testing.assert_close(info["final_state"][bad], before[bad])
        total += int(bad.sum())
    assert batched.counts["non_finite"] == total
    twin = ModelParallelEnv(env, dyn, buffer, horizon=50, seed=1)
    twin.reset()
    for _ in range(50):
        obs, rewards, terms, truncs, infos = twin.step({a: twin.action_space(a).sample() for a in twin.agents})
        assert all(np.isfinite(o).all() for o in obs.values()) and np.isfinite(rewards["agent_0"])
        if infos["agent_0"]["non_finite"]:
            assert truncs["agent_0"] and not twin.agents
            break
        if not twin.agents:
            twin.reset()
    else:
        pytest.fail("the poisoned twin never produced a non-finite step")


def test_disagreement_threshold_cuts_and_counts_trajectories():
    env, buffer, dyn, _ = fitted("gather")
    batched = BatchedModelEnv(env, dyn, buffer, horizon=10, batch_size=100, max_disagreement=1e-12, seed=0)
    batched.reset()
    _, _, terminated, truncated, info = batched.step(_random_actions(env, 100, torch.Generator().manual_seed(0)))
    assert bool((info["cut_by_disagreement"] == ~terminated).all()) and bool(truncated[~terminated].all())
    assert batched.counts["cut_by_disagreement"] == int((~terminated).sum()) > 0
    relaxed = BatchedModelEnv(env, dyn, buffer, horizon=10, batch_size=100, max_disagreement=1e6, seed=0)
    relaxed.reset()
    _, _, _, truncated, info = relaxed.step(_random_actions(env, 100, torch.Generator().manual_seed(0)))
    assert not bool(info["cut_by_disagreement"].any()) and not bool(truncated.any())


def test_predicted_states_are_clipped_to_the_widened_buffer_range():
    env, buffer, dyn, _ = fitted("gather")
    dyn = _copy(dyn)
    _poison(dyn, 1e4)
    batched = BatchedModelEnv(env, dyn, buffer, horizon=10, batch_size=100, clip_margin=0.1, seed=0)
    batched.reset()
    _, _, _, _, info = batched.step(_random_actions(env, 100, torch.Generator().manual_seed(0)))
    low, high = dyn.state_range(0.1)
    final = info["final_state"]
    assert bool(((final >= low) & (final <= high)).all())
    assert bool(info["clipped"].any()) and batched.counts["clipped"] == int(info["clipped"].sum())
    data = buffer.all()
    seen = np.concatenate([data.state, data.next_state])
    width = seen.max(0) - seen.min(0)
    np.testing.assert_allclose(high.numpy(), seen.max(0) + 0.1 * width, rtol=1e-6)


def test_bad_input_is_reported_clearly():
    env, buffer, dyn, _ = fitted("gather")
    unfitted = DynamicsEnsemble.for_env(env, members=2, elites=1, hidden=(8,))
    with pytest.raises(RuntimeError, match="not fitted yet"):
        BatchedModelEnv(env, unfitted, buffer).reset()
    with pytest.raises(ValueError, match="replay buffer is empty"):
        BatchedModelEnv(env, dyn, ReplayBuffer.for_env(env, 10)).reset()
    toy = TwoVariable()
    with pytest.raises(ValueError, match="the buffer does not match the env: state_dim is 1 there but 4 here"):
        BatchedModelEnv(env, dyn, ReplayBuffer.for_env(toy, 10))
    with pytest.raises(ValueError, match="the dynamics ensemble does not match the env"):
        BatchedModelEnv(toy, dyn, ReplayBuffer.for_env(toy, 10))
    batched = BatchedModelEnv(env, dyn, buffer, batch_size=4)
    with pytest.raises(RuntimeError, match="call reset"):
        batched.step({})
    batched.reset()
    with pytest.raises(ValueError, match=r"actions\['agent_0'\] must have shape \(4, 2\), got \(4, 3\)"):
        batched.step({"agent_0": torch.zeros(4, 3), "agent_1": torch.zeros(4, 1)})
    with pytest.raises(ValueError, match=r"start_states must have shape \(4, 4\)"):
        batched.reset(start_states=np.zeros((3, 4)))
    for kwargs, message in (
        ({"horizon": 0}, "horizon=0 is not allowed; it must be a positive finite int"),
        (
            {"max_disagreement": -1.0},
            "max_disagreement=-1.0 is not allowed; it must be a positive finite number or None",
        ),
        ({"start_window": 0}, "start_window=0 is not allowed; it must be a positive finite int or None"),
    ):
        with pytest.raises(ValueError, match=message):
            BatchedModelEnv(env, dyn, buffer, **kwargs)
    plain = LinearEnv()
    no_extras = DynamicsEnsemble.for_env(GatherEnv(), members=1, elites=1, hidden=(4,))
    with pytest.raises(ValueError, match="no is_terminal"):
        BatchedModelEnv(plain, no_extras, ReplayBuffer.for_env(plain, 10))
    twin = ModelParallelEnv(env, dyn, buffer, horizon=1)
    with pytest.raises(RuntimeError, match="call reset"):
        twin.state()
    twin.reset(seed=0)
    with pytest.raises(ValueError, match="'agent_1'.*shape"):
        twin.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})
    with pytest.raises(ValueError, match="missing"):
        twin.step({"agent_0": np.zeros(2)})
    twin.step({"agent_0": np.zeros(2), "agent_1": np.zeros(1)})
    with pytest.raises(ValueError, match="finished model episode; call reset"):
        twin.step({"agent_0": np.zeros(2), "agent_1": np.zeros(1)})


def test_env_without_obs_indices_needs_a_projection_net():
    env, buffer, dyn, _ = fitted("linear")
    blind = DynamicsEnsemble.for_env(env, members=1, elites=1, hidden=(4,), projection_hidden=None)
    with pytest.raises(ValueError, match="no obs_indices"):
        BatchedModelEnv(env, blind, buffer)
    twin = ModelParallelEnv(env, dyn, buffer, seed=0)
    obs, _ = twin.reset()
    expected = dyn.projection.predict(torch.as_tensor(twin.state())[None])
    for agent in env.possible_agents:
        np.testing.assert_allclose(obs[agent], expected[agent][0].numpy(), rtol=1e-6)
