import sys
import types
from importlib.metadata import EntryPoint

import pytest

import marl_lookahead as ml
from marl_lookahead.envs import registry
from marl_lookahead.envs.toy import TwoVariable


def test_builtin_ids_are_listed():
    ids = ml.list_envs()
    for env_id in ["toy/TwoVariable-v0", "toy/CookPurchaser-v0", "mamujoco/HalfCheetah-2x3-v0",
                   "mamujoco/Ant-2x4-v0"]:
        assert env_id in ids
    assert ml.list_envs("toy") == ["toy/CookPurchaser-v0", "toy/TwoVariable-v0"]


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
