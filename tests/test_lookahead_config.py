"""LookaheadConfig by concept: at most 15 top-level fields, the groups, the typed auto scale, and the one
conversion (``LookaheadConfig.from_dict``) that reads flat keys and the trainer.json files written before
the groups existed (``tests/data/trainer_*.json``, saved by that code)."""

import dataclasses
import importlib
import json
import shutil
from pathlib import Path

import pytest

from marl_lookahead.algos import Trainer
from marl_lookahead.algos.lookahead_config import (
    GROUPS,
    AutoScale,
    ExperimentalLevers,
    LookaheadConfig,
    ProbeConfig,
    TwinConfig,
)
from marl_lookahead.algos.update import OffPolicyConfig
from marl_lookahead.checkpoint import write_checkpoint
from stubs import assert_same_state, state_of, toy_trainer

DATA = Path(__file__).parent / "data"


def old_lookahead(name: str) -> dict:
    return json.loads((DATA / name).read_text())["config"]["lookahead"]


def test_the_config_has_at_most_15_top_level_fields_and_no_update_field_of_its_own():
    names = [f.name for f in dataclasses.fields(LookaheadConfig)]
    assert len(names) <= 15
    update_fields = {f.name for f in dataclasses.fields(OffPolicyConfig)}
    for kind in (LookaheadConfig, *GROUPS.values()):
        if kind is not OffPolicyConfig:
            assert not update_fields & {f.name for f in dataclasses.fields(kind)}, kind


def test_an_old_trainer_json_loads_into_the_grouped_config_with_equal_values():
    old = old_lookahead("trainer_levers.json")
    assert old["forecast"] == "twin" and old["lookahead_scale"] == "auto"  # the flat form of before the groups
    expected = LookaheadConfig(
        forecast="learned",
        lookahead_steps=1,
        lookahead_scale=AutoScale(ema=0.8),
        warmup_steps=4,
        twin=TwinConfig(
            model_rollouts=8, model_horizon=3, start_window=50, buffer_size=500, fit_steps=3, fit_every=2,
            first_fit_epochs=2, fit_batch_size=32, fit_holdout=20,
            model_kwargs={"members": 2, "elites": 1, "hidden": [16]}, sample_model=False, max_disagreement=5.0,
        ),
        real_update=OffPolicyConfig(
            rho_bar=0.9, c_bar=0.8, advantage="lambda", is_clip=2.0, clip_around="behaviour", factor_clip=3.0
        ),
        probes=ProbeConfig(diagnostic_every=2),
        experimental=ExperimentalLevers(
            lookahead_rollouts=0.5, lookahead_epochs=1, lookahead_learning_rate=1e-3, lookahead_clip_range=0.3,
            lookahead_target_kl=0.05, lookahead_ensemble=2, shared_order=True, first_agent="start",
            lookahead_critic="copy", lookahead_critic_epochs=1,
        ),
    )  # fmt: skip
    config = LookaheadConfig.from_dict(old)
    assert config == expected
    owner = {f.name: group for group, kind in GROUPS.items() for f in dataclasses.fields(kind)}
    for key, value in old.items():  # every old value, found at its new place
        if key in owner:
            assert getattr(getattr(config, owner[key]), key) == value, key
    assert (config.forecast, config.lookahead_scale.ema) == (old["model"], old["scale_ema"])
    assert LookaheadConfig.from_dict(config.to_dict()) == config  # the new (nested) form reads back


def test_an_old_twin_free_trainer_json_loads_with_its_reflected_scale():
    old = old_lookahead("trainer_random_direction.json")
    config = LookaheadConfig.from_dict(old)
    assert (config.forecast, config.lookahead_scale, config.warmup_steps) == ("random_direction", -1.0, 4)
    assert config.twin.model_horizon == old["model_horizon"] and config.experimental == ExperimentalLevers()


def test_a_checkpoint_with_an_old_trainer_json_resumes_exactly(tmp_path):
    old = old_lookahead("trainer_levers.json")
    config = LookaheadConfig.from_dict(old)
    with toy_trainer("toy/TwoVariable-v0", "happo", lookahead=config) as trainer:
        trainer.learn(3 * trainer.n_envs)
        saved = trainer.save(tmp_path / "new")
        trainer.learn(2 * trainer.n_envs)
        expected = state_of(trainer)
    assert json.loads((saved / "trainer.json").read_text())["config"]["lookahead"] == config.to_dict()

    def with_old_config(folder: Path) -> None:  # the same checkpoint, its trainer.json in the old form
        for path in saved.iterdir():
            if path.name != "manifest.json":
                shutil.copy(path, folder / path.name)
        state = json.loads((folder / "trainer.json").read_text())
        state["config"]["lookahead"] = old
        (folder / "trainer.json").write_text(json.dumps(state))

    with Trainer.load(write_checkpoint(tmp_path / "old", with_old_config), verbose=0) as resumed:
        assert resumed.lookahead_config == config
        resumed.learn(2 * resumed.n_envs)
        assert_same_state(state_of(resumed), expected)


def test_auto_is_a_typed_value_and_the_string_is_read_in_mappings_only():
    assert LookaheadConfig.from_dict({"lookahead_scale": "auto"}).lookahead_scale == AutoScale()
    assert LookaheadConfig.from_dict({"lookahead_scale": "auto", "scale_ema": 0.5}).lookahead_scale == AutoScale(0.5)
    assert LookaheadConfig.from_dict({"lookahead_scale": {"ema": 0.7}}).lookahead_scale == AutoScale(0.7)
    assert LookaheadConfig(lookahead_scale=AutoScale()).to_dict()["lookahead_scale"] == {"ema": 0.9}
    with pytest.raises(ValueError, match="lookahead_scale='auto' is not allowed"):
        LookaheadConfig(lookahead_scale="auto")
    with pytest.raises(ValueError, match=r"scale_ema=1.0 is not allowed; it must be a number in \[0, 1\)"):
        AutoScale(1.0)


def test_nested_and_flat_keys_and_whole_groups_build_the_same_config():
    nested = {"forecast": "oracle", "twin": {"model_rollouts": 4}, "experimental": {"lookahead_ensemble": 3}}
    flat = {"model": "oracle", "model_rollouts": 4, "lookahead_ensemble": 3}
    groups = {"forecast": "oracle", "twin": TwinConfig(model_rollouts=4), "experimental": ExperimentalLevers(
        lookahead_ensemble=3)}  # fmt: skip
    assert LookaheadConfig.from_dict(nested) == LookaheadConfig.from_dict(flat) == LookaheadConfig.from_dict(groups)
    assert LookaheadConfig.from_dict(flat) == LookaheadConfig(
        "oracle", twin=TwinConfig(model_rollouts=4), experimental=ExperimentalLevers(lookahead_ensemble=3)
    )


def test_trainer_dependent_settings_are_checked_by_the_config():
    levers = LookaheadConfig(experimental=ExperimentalLevers(shared_order=True))
    with pytest.raises(ValueError, match="lookahead shared_order=True is not allowed with algo='mappo'"):
        levers.check_trainer("mappo", 2)
    levers.check_trainer("happo", 2)
    copy = LookaheadConfig(experimental=ExperimentalLevers(lookahead_critic="copy"))
    with pytest.raises(ValueError, match="lookahead_critic='copy' is not allowed with algo='ippo'"):
        copy.check_trainer("ippo", 2)
    with pytest.raises(ValueError, match="diagnostic_every=3 is not allowed with n_envs=1"):
        LookaheadConfig(probes=ProbeConfig(3)).check_trainer("happo", 1)


def test_a_forecast_override_replaces_the_presets_old_model_key_and_a_model_override_its_forecast(monkeypatch):
    presets_module = importlib.import_module("marl_lookahead.algos.presets")  # the package's presets is a function
    monkeypatch.setattr(presets_module, "lookahead_preset", lambda env_id, regime=None: {"model": "oracle"})
    assert LookaheadConfig.for_env("any/Env-v0").forecast == "oracle"
    assert LookaheadConfig.for_env("any/Env-v0", forecast="last_step").forecast == "last_step"
    monkeypatch.setattr(presets_module, "lookahead_preset", lambda env_id, regime=None: {"forecast": "last_step"})
    assert LookaheadConfig.for_env("any/Env-v0", model="oracle").forecast == "oracle"
    with pytest.raises(ValueError, match="model='oracle' is not allowed with forecast='learned'"):
        LookaheadConfig.for_env("any/Env-v0", forecast="learned", model="oracle")  # one mapping: a contradiction
