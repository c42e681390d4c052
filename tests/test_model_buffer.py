"""ReplayBuffer: FIFO order, sampling, npz round trips, collection and bad input."""

import numpy as np
import pytest

from marl_lookahead.envs.toy import CookPurchaser, TwoVariable
from marl_lookahead.model import EnvSignature, ReplayBuffer
from stubs import LIMIT, GatherEnv, LinearEnv


def _row(i: float):
    """One transition of the stub envs whose every field encodes ``i``."""
    return dict(
        state=np.full(4, i),
        obs={"agent_0": np.full(2, i), "agent_1": np.full(3, i)},
        actions={"agent_0": np.full(2, i / 100), "agent_1": np.full(1, i / 100)},
        reward=i,
        next_state=np.full(4, i + 0.5),
        next_obs={"agent_0": np.full(2, i + 0.5), "agent_1": np.full(3, i + 0.5)},
        terminated=i % 3 == 0,
        truncated=i % 3 == 1,
    )


def _filled(capacity: int, n: int) -> ReplayBuffer:
    buffer = ReplayBuffer.for_env(LinearEnv(), capacity)
    for i in range(n):
        buffer.add(**_row(i))
    return buffer


def test_fifo_keeps_the_newest_rows_oldest_first():
    buffer = _filled(5, 8)
    assert len(buffer) == 5
    data = buffer.all()
    np.testing.assert_array_equal(data.reward, [3, 4, 5, 6, 7])
    np.testing.assert_array_equal(data.obs["agent_1"][:, 0], [3, 4, 5, 6, 7])
    np.testing.assert_array_equal(data.next_state[:, 0], [3.5, 4.5, 5.5, 6.5, 7.5])
    np.testing.assert_array_equal(data.terminated, [True, False, False, True, False])
    np.testing.assert_array_equal(data.truncated, [False, True, False, False, True])
    np.testing.assert_array_equal(buffer.recent(2).reward, [6, 7])
    np.testing.assert_array_equal(buffer.recent_states(2)[:, 0], [6, 7])
    np.testing.assert_array_equal(buffer.get([-1, 0]).reward, [7, 3])


def test_add_batch_wraps_and_keeps_only_the_newest_capacity_rows():
    buffer = _filled(4, 3)
    rows = [_row(i) for i in range(10, 16)]
    stack = lambda key: np.stack([r[key] for r in rows])  # noqa: E731
    per_agent = lambda key: {a: np.stack([r[key][a] for r in rows]) for a in ("agent_0", "agent_1")}  # noqa: E731
    buffer.add_batch(
        stack("state"),
        per_agent("obs"),
        per_agent("actions"),
        stack("reward"),
        stack("next_state"),
        per_agent("next_obs"),
        stack("terminated"),
        stack("truncated"),
    )
    np.testing.assert_array_equal(buffer.all().reward, [12, 13, 14, 15])
    np.testing.assert_allclose(buffer.all().actions["agent_0"][:, 0], [0.12, 0.13, 0.14, 0.15], rtol=1e-6)


def test_uniform_sampling_is_seeded_and_covers_all_rows():
    buffer = _filled(50, 70)
    first, again = buffer.sample(5000, rng=3), buffer.sample(5000, rng=3)
    np.testing.assert_array_equal(first.reward, again.reward)
    counts = np.bincount(first.reward.astype(int) - 20, minlength=50)
    assert counts.min() > 60 and counts.max() < 145  # expected 100 each
    recent = buffer.sample(300, rng=4, window=10).reward
    assert set(recent) == set(range(60, 70))


def test_npz_round_trip_preserves_rows_order_and_sampling(tmp_path):
    buffer = _filled(6, 9)  # wrapped ring
    path = tmp_path / "buffer.npz"
    buffer.save(path)
    loaded = ReplayBuffer.load(path)
    assert loaded.capacity == 6 and len(loaded) == 6 and loaded.signature == buffer.signature
    for a, b in ((buffer.all(), loaded.all()), (buffer.sample(20, 1), loaded.sample(20, 1))):
        for field in ("state", "reward", "next_state", "terminated", "truncated"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        for field in ("obs", "actions", "next_obs"):
            for agent in buffer.signature.agents:
                np.testing.assert_array_equal(getattr(a, field)[agent], getattr(b, field)[agent])
    loaded.add(**_row(100))  # keeps behaving as a FIFO after loading
    np.testing.assert_array_equal(loaded.all().reward, [4, 5, 6, 7, 8, 100])
    ReplayBuffer.for_env(LinearEnv(), 3).save(tmp_path / "empty.npz")
    assert len(ReplayBuffer.load(tmp_path / "empty.npz")) == 0


def test_collect_random_records_consistent_transitions():
    env = GatherEnv()
    buffer = ReplayBuffer.for_env(env, 1000)
    returns = buffer.collect(env, steps=400, seed=0)
    data = buffer.all()
    assert len(buffer) == 400
    for agent in env.possible_agents:
        idx = env.obs_indices(agent)
        np.testing.assert_array_equal(data.obs[agent], data.state[:, idx])
        np.testing.assert_array_equal(data.next_obs[agent], data.next_state[:, idx])
        assert np.all(np.abs(data.actions[agent]) <= 1)
    done = data.terminated | data.truncated
    np.testing.assert_array_equal(data.next_state[:-1][~done[:-1]], data.state[1:][~done[:-1]])
    np.testing.assert_array_equal(data.terminated, np.abs(data.next_state[:, 0]) > LIMIT)
    assert len(returns) == int(done.sum()) > 0
    again = ReplayBuffer.for_env(env, 1000)
    again.collect(GatherEnv(), steps=400, seed=0)
    np.testing.assert_array_equal(again.all().state, data.state)


class _ConstantModel:
    """SB3-style stand-in: predict(obs, deterministic) -> (action, state)."""

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def predict(self, obs, deterministic=False):
        return self.action, None


def test_collect_with_a_dict_of_models_stores_clipped_actions():
    env = LinearEnv()
    buffer = ReplayBuffer.for_env(env, 100)
    policy = {"agent_0": _ConstantModel([0.5, 3.0]), "agent_1": _ConstantModel([-0.25])}
    buffer.collect(env, policy=policy, steps=10, seed=1)
    np.testing.assert_array_equal(buffer.all().actions["agent_0"], np.tile([0.5, 1.0], (10, 1)))
    np.testing.assert_array_equal(buffer.all().actions["agent_1"], np.full((10, 1), -0.25))


def test_collect_on_a_discrete_toy_game():
    env = CookPurchaser()
    buffer = ReplayBuffer.for_env(env, 100)
    returns = buffer.collect(env, steps=30, seed=0)
    data = buffer.all()
    assert data.actions["agent_0"].dtype == np.int64 and data.actions["agent_0"].shape == (30,)
    assert data.terminated.all() and len(returns) == 30
    np.testing.assert_allclose(data.reward, env.unwrapped.PAYOFF[data.actions["agent_0"], data.actions["agent_1"]])


def test_bad_input_is_reported_clearly():
    buffer = _filled(5, 2)
    row = _row(9)
    with pytest.raises(ValueError, match=r"states must have shape \(1, 4\), got \(1, 5\)"):
        buffer.add(**{**row, "state": np.zeros(5)})
    with pytest.raises(ValueError, match=r"obs must have one entry per agent"):
        buffer.add(**{**row, "obs": {"agent_0": np.zeros(2)}})
    with pytest.raises(ValueError, match=r"actions\['agent_1'\] must have shape \(1, 1\), got \(1, 2\)"):
        buffer.add(**{**row, "actions": {"agent_0": np.zeros(2), "agent_1": np.zeros(2)}})
    with pytest.raises(ValueError, match="capacity=0 is not allowed; it must be a positive finite int"):
        ReplayBuffer.for_env(LinearEnv(), 0)
    empty = ReplayBuffer.for_env(LinearEnv(), 5)
    for call in (empty.all, lambda: empty.sample(3), lambda: empty.recent_states(2)):
        with pytest.raises(ValueError, match="replay buffer is empty"):
            call()
    with pytest.raises(IndexError, match="buffer indices"):
        buffer.get([2])
    toy = TwoVariable()
    with pytest.raises(ValueError, match="does not match the env: agents|state_dim"):
        buffer.collect(toy, steps=1)
    with pytest.raises(ValueError, match="policy must map every agent"):
        buffer.collect(LinearEnv(), policy={"agent_0": _ConstantModel([0, 0])}, steps=1)


def test_signature_round_trip_and_mismatch_message():
    signature = EnvSignature.from_env(LinearEnv())
    assert EnvSignature.from_dict(signature.to_dict()) == signature
    other = EnvSignature.from_env(TwoVariable())
    with pytest.raises(ValueError, match=r"the buffer does not match the model: state_dim is 1 there but 4 here"):
        signature.require_same(other, "the buffer", "the model")
