import subprocess
import sys
import types
from importlib.metadata import EntryPoint

import pytest

import marl_lookahead as ml
from marl_lookahead.envs import registry
from marl_lookahead.envs.toy import TwoVariable


def test_builtin_ids_are_listed():
    ids = ml.list_envs()
    for env_id in ["toy/TwoVariable-v0", "toy/CookPurchaser-v0", "mamujoco/HalfCheetah-2x3-v0", "mamujoco/Ant-2x4-v0"]:
        assert env_id in ids
    toy = ml.list_envs("toy")
    assert toy == sorted(env_id for env_id in ids if env_id.startswith("toy/"))
    assert {"toy/CookPurchaser-v0", "toy/TwoVariable-v0"} <= set(toy)


def test_make_builds_a_fresh_env_each_time():
    first, second = ml.make("toy/TwoVariable-v0"), ml.make("toy/TwoVariable-v0")
    assert isinstance(first, TwoVariable) and first is not second


def test_unknown_id_lists_close_matches():
    with pytest.raises(ValueError, match="Did you mean: mamujoco/HalfCheetah-2x3-v0"):
        ml.make("mamujoco/HalfCheeta-2x3-v0")
    with pytest.raises(ValueError, match="list_envs"):
        ml.make("nothing/like-this")


def test_register_a_callable_and_kwargs_override():
    calls = []

    def factory(level=1):
        calls.append(level)
        return TwoVariable()

    ml.register("test/Factory-v0", factory, level=2)
    try:
        ml.make("test/Factory-v0")
        ml.make("test/Factory-v0", level=3)
        assert calls == [2, 3]
        with pytest.raises(ValueError, match="already registered"):
            ml.register("test/Factory-v0", factory)
        ml.register("test/Factory-v0", "marl_lookahead.envs.toy:CookPurchaser", override=True)
        assert type(ml.make("test/Factory-v0")).__name__ == "CookPurchaser"
    finally:
        registry._REGISTRY.pop("test/Factory-v0", None)


@pytest.mark.parametrize("bad_id", ["NoNamespace-v0", "has space/x-v0", 3])
def test_register_rejects_bad_ids(bad_id):
    with pytest.raises(ValueError, match="env_id must be"):
        ml.register(bad_id, TwoVariable)


def test_register_rejects_bad_entry_point():
    with pytest.raises(ValueError, match="entry_point"):
        ml.register("test/Bad-v0", "not-a-module-path")
    with pytest.raises(ValueError, match="vector_entry_point for 'test/Bad-v0' must be a callable"):
        ml.register("test/Bad-v0", TwoVariable, vector_entry_point=3)
    assert "test/Bad-v0" not in ml.list_envs()


def test_vector_entry_point_is_make_vecs_default_backend():
    calls = []

    def native(n_envs, **kwargs):
        calls.append((n_envs, kwargs))
        return "native vector env"

    def single(level):
        return TwoVariable()

    ml.register("test/Native-v0", single, vector_entry_point=native, level=1)
    try:
        assert ml.make_vec("test/Native-v0", 4, seed=3, level=2) == "native vector env"
        assert ml.make_vec("test/Native-v0", 2, backend="native") == "native vector env"
        assert calls == [
            (4, {"seed": 3, "on_non_finite": "ignore", "level": 2}),
            (2, {"seed": None, "on_non_finite": "ignore", "level": 1}),
        ]
        with ml.make_vec("test/Native-v0", 2, backend="sync") as vec:  # Python-level copies still work
            assert isinstance(vec, ml.VecParallelEnv) and vec.backend == "sync"
        with pytest.raises(ValueError, match="step_timeout=1.0 needs backend='async' or 'ray' .* got backend='native'"):
            ml.make_vec("test/Native-v0", 2, step_timeout=1.0)
        with pytest.raises(ValueError, match=r"one of \('sync', 'async', 'ray', 'native'\) for 'test/Native-v0'"):
            ml.make_vec("test/Native-v0", 2, backend="threads")
        with pytest.raises(ValueError, match="has no native vector env"):
            registry.spec("toy/TwoVariable-v0").make_vec(2)
    finally:
        registry._REGISTRY.pop("test/Native-v0", None)


def test_smax_ids_are_registered_without_importing_jax():
    ids = ml.list_envs("smax")
    for env_id in ["smax/3m-v0", "smax/2s3z-v0", "smax/3s5z-v0", "smax/8m-v0", "smax/5m_vs_6m-v0"]:
        assert env_id in ids
        assert registry.spec(env_id).vector_entry_point == "marl_lookahead.envs.smax:SMAXVecEnv"
    code = "import sys, marl_lookahead as ml; ml.list_envs(); print('jax' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_third_party_entry_point_group(monkeypatch):
    plugin = types.ModuleType("fake_marl_plugin")

    def register_plugin_envs():
        ml.register("plugin/Game-v0", TwoVariable)

    plugin.register_plugin_envs = register_plugin_envs
    monkeypatch.setitem(sys.modules, "fake_marl_plugin", plugin)
    point = EntryPoint("fake", "fake_marl_plugin:register_plugin_envs", registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "entry_points", lambda group: [point] if group == point.group else [])
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_loaded", False)
    assert "plugin/Game-v0" in ml.list_envs()
    assert isinstance(ml.make("plugin/Game-v0"), TwoVariable)
