"""DynamicsEnsemble(optimizer_impl=): the AdamW implementation of the ensemble's optimizer."""

import pytest
import torch

from marl_lookahead.model import DynamicsEnsemble, ReplayBuffer
from stubs import GatherEnv


def _fit(impl, buffer, env):
    dyn = DynamicsEnsemble.for_env(env, members=3, elites=2, hidden=(16, 16), seed=0, optimizer_impl=impl)
    dyn.fit(buffer, max_epochs=2, batch_size=64)
    dyn.fit(buffer, max_steps=5, batch_size=64)  # an incremental refit continues the optimizer state
    return dyn


def test_foreach_fits_bit_for_bit_like_the_default_and_fused_within_rounding(tmp_path):
    env = GatherEnv()
    buffer = ReplayBuffer.for_env(env, 1000)
    buffer.collect(env, steps=600, seed=0)
    default, foreach, fused = (_fit(impl, buffer, env) for impl in (None, "foreach", "fused"))
    assert "optimizer_impl" not in default.config  # default configs (and checkpoints) are as before the option
    assert default.optimizer.param_groups[0]["foreach"] is None and foreach.optimizer.param_groups[0]["foreach"]
    assert fused.optimizer.param_groups[0]["fused"]
    for p, q, r in zip(default.net.parameters(), foreach.net.parameters(), fused.net.parameters()):
        assert torch.equal(p, q)
        torch.testing.assert_close(r, p, rtol=1e-4, atol=1e-5)
    path = tmp_path / "dyn.pt"
    foreach.save(path)
    loaded = DynamicsEnsemble.load(path)
    assert loaded.config["optimizer_impl"] == "foreach" and loaded.optimizer.param_groups[0]["foreach"]


def test_unknown_optimizer_impl_is_refused_naming_the_choices():
    allowed = r"use one of \(None, 'foreach', 'fused'\)"
    with pytest.raises(ValueError, match=rf"optimizer_impl='adam' is not allowed; {allowed}"):
        DynamicsEnsemble.for_env(GatherEnv(), members=2, elites=1, hidden=(8,), optimizer_impl="adam")
