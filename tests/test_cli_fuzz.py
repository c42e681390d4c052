"""Fuzzing the console script in-process: ``train`` with ``--set`` assignments, ``--seed`` and config
files, and ``sweep`` with specs, all drawn from a grammar of valid and invalid ones. Every call exits
with 0 or 2 (an exception out of ``main`` is a traceback) and writes nothing outside ``--out`` (train)
or the sweep's directory. Valid values are kept tiny so that the runs they start take a second."""

import json
import os
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marl_lookahead import sweep
from marl_lookahead.cli import main

ENV = "toy/TwoVariable-v0"
FUZZ = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
BAD = st.one_of(
    st.integers(max_value=-1),
    st.integers(min_value=10**13),
    st.floats(allow_nan=True, allow_infinity=True).filter(lambda x: not 0 < x < 1),
    st.text(max_size=4),
    st.lists(st.integers(0, 3), max_size=2),
    st.just({"a": 1}),
)


def good_or_bad(good):
    return st.one_of(good, BAD)


VALUES = {  # key: its valid values (tiny) or invalid ones
    "steps": good_or_bad(st.integers(1, 48)),
    "seed": good_or_bad(st.integers(0, 3)),
    "n_envs": good_or_bad(st.integers(1, 3)),
    "checkpoint_every": good_or_bad(st.integers(0, 32)),
    "keep_checkpoints": good_or_bad(st.none() | st.integers(1, 3)),
    "eval_every": good_or_bad(st.integers(0, 32)),
    "eval_episodes": good_or_bad(st.integers(1, 2)),
    "gamma": good_or_bad(st.floats(0, 1)),
    "ppo.n_steps": good_or_bad(st.integers(2, 16)),
    "ppo.batch_size": good_or_bad(st.integers(2, 16)),
    "ppo.n_epochs": good_or_bad(st.integers(1, 2)),
    "ppo.learning_rate": good_or_bad(st.floats(1e-5, 1e-2)),
    "ppo.clip_range": good_or_bad(st.floats(0.05, 0.3)),
    "ppo.ent_coef": good_or_bad(st.floats(0, 0.01)),
    "ppo.policy_kwargs.net_arch": good_or_bad(st.lists(st.integers(1, 8), min_size=1, max_size=2)),
    "ppo.policy_kwargs.activation_fn": st.sampled_from(["tanh", "relu", "nope", 3]),
    "critic_kwargs.learning_rate": good_or_bad(st.floats(1e-5, 1e-2)),
    **{key: st.integers(0, 3) for key in ("bogus", "ppo.bogus", "env_kwargs.bogus", "lookahead.bogus")},
    **{key: st.integers(0, 3) for key in ("critic_kwargs.bogus", "ppo.policy_kwargs.bogus", "steps.x", "ppo")},
    **{key: st.integers(0, 3) for key in ("ppo.seed", "ppo.device", "ppo._init_setup_model")},
}
RAW = st.sampled_from(["", "=", "ppo.", ".x", "a..b=1", "seed", "steps=[unclosed", "seed=!!python/object:os.system x"])
ASSIGNMENT = st.one_of(
    st.sampled_from(sorted(VALUES)).flatmap(lambda key: VALUES[key].map(lambda v: f"{key}={json.dumps(v)}")), RAW
)


def nest(assignments):
    """A config file's mapping from ``key=value`` assignments (dotted keys nested)."""
    config = {}
    for assignment in assignments:
        key, _, raw = assignment.partition("=")
        *parents, leaf = key.split(".")
        target = config
        for part in parents:
            target = target.setdefault(part, {}) if isinstance(target.get(part, {}), dict) else {}
        try:
            target[leaf] = yaml.safe_load(raw)
        except yaml.YAMLError:
            target[leaf] = raw
    return config


def files_under(root):
    return {p for p in Path(root).rglob("*")}


def run_cli(argv):
    try:
        return main(argv)
    except SystemExit as exit_:  # argparse's own errors
        return exit_.code


@FUZZ
@given(
    sets=st.lists(ASSIGNMENT, max_size=3),
    config=st.none() | st.lists(ASSIGNMENT, max_size=3).map(nest) | st.sampled_from(["[unclosed", "- a\n- b", "7"]),
    seed=st.none() | st.integers(-1, 2).map(str) | st.just("x"),
)
def test_train_exits_0_or_2_and_writes_only_under_out(monkeypatch, sets, config, seed):
    with tempfile.TemporaryDirectory() as root:
        monkeypatch.chdir(root)
        argv = ["train", ENV, "--out", "out", "--no-progress", "--steps", "16"]
        argv += ["--set", "ppo.n_steps=8", "--set", "ppo.batch_size=8", "--set", "n_envs=2"]
        if config is not None:
            Path("run.yaml").write_text(config if isinstance(config, str) else yaml.safe_dump(config))
            argv += ["--config", "run.yaml"]
        for assignment in sets:
            argv += ["--set", assignment]
        if seed is not None:
            argv += ["--seed", seed]
        before = files_under(root)
        assert run_cli(argv) in (0, 2), argv
        written = files_under(root) - before
        outside = sorted(str(p) for p in written if not p.is_relative_to(Path(root) / "out"))
        assert not outside, (argv, outside)


SPEC_VALUES = {
    "name": st.sampled_from(["ok", "..", ".", "a/b", "", "x\\y", 3, None]),
    "envs": st.sampled_from([[ENV], [], ["toy/Nope-v0"], ENV, [3]]),
    "algos": st.sampled_from([["mappo"], ["qmix"], ["lookahead-happo+v"], [], "happo"]),
    "seeds": good_or_bad(st.integers(1, 2) | st.just([0, 1])) | st.just(10**9) | st.just([0, 0]),
    "steps": good_or_bad(st.integers(1, 32)) | st.just("1e30"),
    "grid": st.sampled_from([{}, {"ppo.n_epochs": [1, 2]}, {"ppo.n_epochs": list(range(300))}, {"x": []}]),
    "config": st.sampled_from([{}, {"ppo": {"learning_rate": -1}}, {"n_envs": 0}, {"ppo": {"bogus": 1}}, [1]]),
    "eval": st.sampled_from([{"every": 16}, {"every": -1}, {"episodes": 0}, {"bogus": 1}, 3]),
    "variants": st.sampled_from([{}, {"v": {"lookahead_epochs": 0}}, {"v": {"bogus": 1}}, []]),
    "resources": st.sampled_from([{"cpu": 1}, {"cpu": -1}, {"gpu": 99}, {"tpu": 1}]),
    "max_failures": good_or_bad(st.integers(0, 2)),
    "workers": good_or_bad(st.none() | st.integers(1, 2)),
    "bogus": st.just(1),
}


@pytest.fixture
def no_trials(monkeypatch):
    """The local backend without its process pool: the spec is checked and saved, the trials (covered
    by test_sweep.py) are not run."""
    monkeypatch.setattr(sweep, "_run_local", lambda spec, todo, resume, trust_pickle, echo: {})


@settings(FUZZ, max_examples=120)
@given(
    changes=st.dictionaries(st.sampled_from(sorted(SPEC_VALUES)), st.none(), min_size=1, max_size=2).flatmap(
        lambda keys: st.fixed_dictionaries({k: SPEC_VALUES[k] for k in keys})
    )
)
def test_sweep_specs_exit_0_or_2_and_write_only_under_the_sweep_dir(monkeypatch, no_trials, changes):
    with tempfile.TemporaryDirectory() as root:
        monkeypatch.chdir(root)
        spec = {"envs": [ENV], "algos": ["mappo"], "steps": 16, "storage": "sweeps", "name": "ok", **changes}
        spec["config"] = spec["config"] if "config" in changes else {"ppo": {"n_steps": 8, "batch_size": 8}}
        Path("spec.yaml").write_text(yaml.safe_dump(spec))
        before = files_under(root)
        assert run_cli(["sweep", "spec.yaml", "--backend", "local"]) in (0, 2), spec
        written = files_under(root) - before
        name = spec.get("name")
        one_part = isinstance(name, str) and name not in ("", ".", "..") and Path(name).parts == (name,)
        inside = Path(root) / "sweeps" / name if one_part else None  # else nothing may be written
        storage = Path(root) / "sweeps"
        outside = sorted(str(p) for p in written if p != storage and not (inside and p.is_relative_to(inside)))
        assert not outside, (spec, outside)
        assert os.getcwd() == root
