"""The env transport as one value (VecConfig): checked in one place, passed from a run config to the
Trainer to make_vec, saved in checkpoints, and the flat keys of older versions still load."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

import marl_lookahead as ml
from marl_lookahead import runs
from marl_lookahead.algos import Trainer, agent_models
from marl_lookahead.algos.state import LOADABLE_OVERRIDES
from marl_lookahead.envs.vec_config import LEGACY_KEYS, VecConfig, nest_legacy_keys, vec_config

ENV = "toy/TwoVariable-v0"
# written by Trainer.save before the transport was one value: vec_backend="sync", on_non_finite="reset"
OLD_CHECKPOINT = Path(__file__).parent / "data" / "transport_checkpoint"


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"backend": "threads"}, r"backend must be None or one of \('sync', 'async', 'ray', 'native'\)"),
        ({"on_non_finite": "skip"}, "on_non_finite must be one of"),
        ({"backend": "async", "step_timeout": 0}, "step_timeout=0 is not allowed"),
        ({"step_timeout": 5.0}, r"step_timeout=5.0 needs backend='async' or 'ray' .*got backend=None"),
        ({"backend": "sync", "envs_per_actor": 2}, "envs_per_actor=2 needs backend='ray', got backend='sync'"),
        ({"backend": "ray", "envs_per_actor": 0}, "envs_per_actor=0 is not allowed"),
        ({"backend": "ray", "on_worker_failure": "ignore"}, "on_worker_failure must be one of"),
        ({"backend": "ray", "max_restarts": -2}, "max_restarts must be an integer >= -1"),
        ({"address": "auto"}, "address='auto' needs backend='ray', got backend=None"),
        ({"backend": "sync", "start_method": "spawn"}, "start_method='spawn' needs backend='async'"),
        ({"backend": "ray", "start_method": "fork"}, "start_method for env processes inside Ray actors"),
    ],
)
def test_every_option_is_checked_on_construction(fields, message):
    with pytest.raises(ValueError, match=message):
        VecConfig(**fields)


def test_vec_config_takes_a_config_a_backend_name_a_mapping_or_none():
    given = VecConfig("async", step_timeout=3.0)
    assert vec_config(given, on_non_finite="raise") is given  # taken as it is
    assert vec_config("ray", on_non_finite="raise") == VecConfig("ray", on_non_finite="raise")
    assert vec_config({"backend": "sync"}, on_non_finite="raise") == VecConfig("sync", on_non_finite="raise")
    assert vec_config({"on_non_finite": "reset"}, on_non_finite="raise").on_non_finite == "reset"
    assert vec_config(None) == VecConfig()
    with pytest.raises(TypeError, match=r"unknown vec field\(s\) \['vec_backend'\]; VecConfig fields: backend"):
        vec_config({"vec_backend": "sync"})
    with pytest.raises(TypeError, match="vec=3 is not allowed"):
        vec_config(3)


def test_make_vec_takes_the_value_or_its_fields_but_not_both():
    with (
        ml.make_vec(ENV, 2, VecConfig("sync", on_non_finite="reset"), seed=0) as a,
        ml.make_vec(ENV, 2, backend="sync", on_non_finite="reset", seed=0) as b,
    ):
        assert a.vec == b.vec == VecConfig("sync", on_non_finite="reset")
        assert a.on_non_finite == "reset"
    with pytest.raises(TypeError, match=r"make_vec got vec='sync' and \['step_timeout'\]"):
        ml.make_vec(ENV, 2, "sync", step_timeout=1.0)


def test_the_trainer_passes_its_value_to_make_vec_and_saves_every_field(tmp_path):
    models = agent_models(ENV, seed=0, n_steps=8, batch_size=16, n_epochs=1, policy_kwargs=dict(net_arch=[4]))
    with Trainer(ENV, models, n_envs=2, seed=0, verbose=0, vec={"backend": "sync"}) as trainer:
        assert trainer.vec == VecConfig("sync", on_non_finite="raise")  # the Trainer's default: stop on NaN/inf
        assert trainer.vec_env.vec == trainer.vec
        trainer.learn(16)
        path = trainer.save(tmp_path / "ckpt")
    config = json.loads((path / "trainer.json").read_text())["config"]
    assert config["vec"] == dataclasses.asdict(trainer.vec)
    assert not set(LEGACY_KEYS) & set(config)
    assert "vec" in LOADABLE_OVERRIDES


def test_a_checkpoint_with_the_flat_transport_keys_of_older_versions_loads_and_goes_on(tmp_path):
    saved = json.loads((OLD_CHECKPOINT / "trainer.json").read_text())["config"]
    assert {"vec_backend", "on_non_finite", "step_timeout"} <= set(saved) and "vec" not in saved
    path = shutil.copytree(OLD_CHECKPOINT, tmp_path / "old")
    with Trainer.load(path, verbose=0) as trainer:
        assert trainer.vec == VecConfig("sync", on_non_finite="reset")
        assert trainer.vec_env.on_non_finite == "reset" and trainer.num_timesteps == 16
        trainer.learn(16)
        assert trainer.num_timesteps == 32
        again = trainer.save(tmp_path / "new")
    assert json.loads((again / "trainer.json").read_text())["config"]["vec"]["on_non_finite"] == "reset"
    with Trainer.load(path, verbose=0, vec={"on_non_finite": "ignore"}) as trainer:  # a field of the saved one
        assert trainer.vec == VecConfig("sync", on_non_finite="ignore")


def test_flat_keys_of_older_versions_go_under_vec_once():
    assert nest_legacy_keys({"algo": "mappo", "vec_backend": "ray", "envs_per_actor": 4}) == {
        "algo": "mappo",
        "vec": {"backend": "ray", "envs_per_actor": 4},
    }
    assert nest_legacy_keys({"vec": {"backend": "ray"}, "step_timeout": 9}) == {
        "vec": {"backend": "ray", "step_timeout": 9}
    }
    with pytest.raises(ValueError, match=r"\['vec_backend'\] and vec's \['backend'\] set the same"):
        nest_legacy_keys({"vec": {"backend": "ray"}, "vec_backend": "sync"})


def test_run_configs_hold_the_transport_under_vec_and_check_it_at_once():
    config = runs.validate({"env": ENV, "vec_backend": "ray", "envs_per_actor": 4})  # README's --set keys
    assert config["vec"] == {"backend": "ray", "envs_per_actor": 4} and "vec_backend" not in config
    updated = {"env": ENV}
    runs.apply_set(updated, "vec.backend=async")
    runs.apply_set(updated, "vec.step_timeout=30")
    assert runs.validate(updated)["vec"] == {"backend": "async", "step_timeout": 30}
    with pytest.raises(runs.ConfigError, match="vec: envs_per_actor=4 needs backend='ray', got backend='sync'"):
        runs.validate({"env": ENV, "vec": {"backend": "sync", "envs_per_actor": 4}})
    with pytest.raises(runs.ConfigError, match=r"vec: unknown vec field\(s\) \['workers'\]"):
        runs.validate({"env": ENV, "vec": {"workers": 2}})
    with pytest.raises(runs.ConfigError, match="set the same transport option"):
        runs.validate({"env": ENV, "vec": {"backend": "sync"}, "vec_backend": "ray"})


def test_a_sweep_grid_reaches_into_the_transport():
    from marl_lookahead import sweep

    spec = {"envs": [ENV], "algos": ["mappo"], "steps": 100, "backend": "local"}
    spec.update(grid={"vec.backend": ["sync", "async"]}, config={"vec": {"on_non_finite": "reset"}})
    vecs = [trial.config["vec"] for trial in sweep.trials(sweep.check_spec(spec))]
    assert vecs == [{"on_non_finite": "reset", "backend": "sync"}, {"on_non_finite": "reset", "backend": "async"}]
    spec["config"] = {"vec_backend": "sync"}  # an older spec's flat key, and the grid's vec.backend
    with pytest.raises(sweep.SweepSpecError, match="set the same transport option"):
        sweep.check_spec(spec)
