"""GAE and V-trace against brute-force sums written straight from their definitions."""

import numpy as np
import pytest

from marl_lookahead.algos.returns import gae, vtrace


def random_rollout(rng, t=12, n=5, p_term=0.15, p_trunc=0.1):
    terminated = rng.random((t, n)) < p_term
    truncated = ~terminated & (rng.random((t, n)) < p_trunc)
    return dict(
        rewards=rng.normal(size=(t, n)),
        values=rng.normal(size=(t, n)),
        next_values=rng.normal(size=(t, n)),
        terminated=terminated,
        truncated=truncated,
    )


def episode_end(done, s):
    """Last index of the trajectory segment that contains step s (an episode end or the batch end)."""
    t = s
    while t < len(done) - 1 and not done[t]:
        t += 1
    return t


def brute_force_vtrace(r, v, nv, term, trunc, rho, gamma, lam, rho_bar, c_bar, trace_shortened_by=0):
    """v_s = V(x_s) + sum_{t=s}^{end} gamma^(t-s) (prod_{i=s}^{t-1} c_i) rhobar_t delta_t, per env.

    ``trace_shortened_by=1`` ends the trace product one factor early (i = s .. t-2).
    """
    done = term | trunc
    targets = np.zeros_like(r)
    for j in range(r.shape[1]):
        for s in range(r.shape[0]):
            total = 0.0
            for t in range(s, episode_end(done[:, j], s) + 1):
                delta = r[t, j] + gamma * (1 - term[t, j]) * nv[t, j] - v[t, j]
                trace = np.prod([lam * min(c_bar, rho[i, j]) for i in range(s, t - trace_shortened_by)])
                total += gamma ** (t - s) * trace * min(rho_bar, rho[t, j]) * delta
            targets[s, j] = v[s, j] + total
    return targets


def scalable_agent_oracle(*args):
    """DeepMind's test oracle with its off-by-one: the trace product stops at t-2 (cs[s:t-1])."""
    return brute_force_vtrace(*args, trace_shortened_by=1)


@pytest.mark.parametrize("advantage", ["action", "lambda"])
@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (0.5, 0.0), (1.0, 0.7)])
@pytest.mark.parametrize("seed", range(3))
def test_vtrace_equals_gae_when_on_policy(gamma, lam, seed, advantage):
    data = random_rollout(np.random.default_rng(seed))
    ret_gae, adv_gae = gae(**data, gamma=gamma, gae_lambda=lam)
    ret_vt, adv_vt = vtrace(**data, log_rho=np.zeros((12, 5)), gamma=gamma, gae_lambda=lam, advantage=advantage)
    np.testing.assert_allclose(adv_vt, adv_gae, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ret_vt, ret_gae, rtol=0, atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_gae_matches_brute_force_sum(seed):
    rng = np.random.default_rng(seed)
    d = random_rollout(rng)
    gamma, lam = 0.97, 0.9
    _, adv = gae(**d, gamma=gamma, gae_lambda=lam)
    done = d["terminated"] | d["truncated"]
    delta = d["rewards"] + gamma * (1 - d["terminated"]) * d["next_values"] - d["values"]
    for j in range(5):
        for s in range(12):
            end = episode_end(done[:, j], s)
            expected = sum((gamma * lam) ** (t - s) * delta[t, j] for t in range(s, end + 1))
            assert adv[s, j] == pytest.approx(expected, abs=1e-10)


@pytest.mark.parametrize("rho_bar,c_bar", [(1.0, 1.0), (2.0, 0.5), (0.8, 1.5)])
@pytest.mark.parametrize("seed", range(3))
def test_vtrace_matches_brute_force_for_random_rho(rho_bar, c_bar, seed):
    rng = np.random.default_rng(seed)
    d = random_rollout(rng)
    rho = np.exp(rng.normal(scale=0.8, size=(12, 5)))  # both sides of 1
    assert (rho < 1).mean() > 0.2 and (rho > 1).mean() > 0.2
    gamma, lam = 0.95, 0.9
    targets, adv = vtrace(
        **d,
        log_rho=np.log(rho),
        gamma=gamma,
        gae_lambda=lam,
        rho_bar=rho_bar,
        c_bar=c_bar,
        advantage="lambda",
    )
    args = (
        d["rewards"],
        d["values"],
        d["next_values"],
        d["terminated"],
        d["truncated"],
        rho,
        gamma,
        lam,
        rho_bar,
        c_bar,
    )
    expected = brute_force_vtrace(*args)
    np.testing.assert_allclose(targets, expected, rtol=0, atol=1e-10)
    np.testing.assert_allclose(adv, expected - d["values"], rtol=0, atol=1e-10)
    # the off-by-one oracle would disagree on this data, so the test can tell the two apart
    assert np.abs(scalable_agent_oracle(*args) - expected).max() > 1e-3


def test_vtrace_action_advantage_has_no_weight_at_the_sampled_step():
    rng = np.random.default_rng(7)
    d = random_rollout(rng)
    rho = np.exp(rng.normal(scale=0.5, size=(12, 5)))
    gamma, lam = 0.9, 0.8
    targets, adv = vtrace(**d, log_rho=np.log(rho), gamma=gamma, gae_lambda=lam)  # "action" by default
    args = (d["rewards"], d["values"], d["next_values"], d["terminated"], d["truncated"], rho, gamma, lam)
    expected_targets = brute_force_vtrace(*args, 1.0, 1.0)
    np.testing.assert_allclose(targets, expected_targets, rtol=0, atol=1e-10)
    done = d["terminated"] | d["truncated"]
    for j in range(5):
        for s in range(12):
            delta = d["rewards"][s, j] + gamma * (1 - d["terminated"][s, j]) * d["next_values"][s, j]
            delta -= d["values"][s, j]
            # inside a trajectory: lambda-mix of V(s') and the V-trace target v(s'); neither depends on rho_s
            later = 0.0 if done[s, j] or s == 11 else expected_targets[s + 1, j] - d["values"][s + 1, j]
            assert adv[s, j] == pytest.approx(delta + gamma * lam * later, abs=1e-10)
    scaled = rho.copy()
    scaled[3] *= 0.1  # the ratio at step 3 changes the step-3 advantage only in the "lambda" form
    _, adv_scaled = vtrace(**d, log_rho=np.log(scaled), gamma=gamma, gae_lambda=lam)
    np.testing.assert_array_equal(adv_scaled[3], adv[3])
    _, lam_form = vtrace(**d, log_rho=np.log(scaled), gamma=gamma, gae_lambda=lam, advantage="lambda")
    assert not np.allclose(lam_form[3], adv[3])


def test_truncation_bootstraps_and_termination_cuts():
    # one env, three steps; the episode is truncated at t=1, the next one terminates at t=2
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [0.25], [4.0]])
    nv = np.array([[0.25], [10.0], [99.0]])  # V(s_1), V(final state of the truncated episode), ignored
    term = np.array([[False], [False], [True]])
    trunc = np.array([[False], [True], [False]])
    gamma, lam = 0.9, 0.5
    _, adv = gae(r, v, nv, term, trunc, gamma, lam)
    a2 = 3.0 - 4.0
    a1 = 2.0 + gamma * 10.0 - 0.25
    a0 = (1.0 + gamma * 0.25 - 0.5) + gamma * lam * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], atol=1e-12)


def test_bad_shapes_and_options_are_named():
    d = random_rollout(np.random.default_rng(0))
    with pytest.raises(ValueError, match="next_values has shape"):
        gae(**{**d, "next_values": np.zeros((12, 4))}, gamma=0.9, gae_lambda=0.9)
    with pytest.raises(ValueError, match="truncated has shape"):
        gae(**{**d, "truncated": np.zeros((12, 1), bool)}, gamma=0.9, gae_lambda=0.9)
    with pytest.raises(ValueError, match="log_rho has shape"):
        vtrace(**d, log_rho=np.zeros(12), gamma=0.9, gae_lambda=0.9)
    with pytest.raises(ValueError, match="advantage='td'"):
        vtrace(**d, log_rho=np.zeros((12, 5)), gamma=0.9, gae_lambda=0.9, advantage="td")
    with pytest.raises(ValueError, match="rho_bar=0"):
        vtrace(**d, log_rho=np.zeros((12, 5)), gamma=0.9, gae_lambda=0.9, rho_bar=0)
