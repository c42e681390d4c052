"""The HalfCheetah models without the deprecated ``settotalmass``: the same compiled physics, a larger
visual floor, and env creation that stays clean with warnings as errors."""

import os
import subprocess
import sys
import textwrap

import mujoco
import numpy as np
import pytest

from marl_lookahead.envs.mamujoco.coupled import coupled_xml
from marl_lookahead.envs.mamujoco.many_segment import ASSETS
from marl_lookahead.envs.mamujoco.model_xml import FLOOR_HALF_SIZE, explicit_inertials, render_ready

# the only arrays a larger visual floor changes: the plane's size and its material's checker repeat
VISUAL = {"geom_size", "mat_texrepeat"}


def half_cheetah_xml():
    with open(os.path.join(ASSETS, "half_cheetah.xml")) as handle:
        return handle.read()


def compile_collecting_warnings(text):
    messages = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        return mujoco.MjModel.from_xml_string(text), messages
    finally:
        mujoco.set_mju_user_warning(previous)


def differing_arrays(a, b):
    arrays = [name for name in dir(a) if not name.startswith("_") and isinstance(getattr(a, name), np.ndarray)]
    return {name for name in arrays if not np.array_equal(getattr(a, name), getattr(b, name))}


@pytest.mark.parametrize("source", [half_cheetah_xml, coupled_xml], ids=["half_cheetah", "coupled_half_cheetah"])
def test_rewritten_model_has_the_masses_settotalmass_set_and_compiles_without_warnings(source):
    text = source()
    assert 'settotalmass="14"' in text
    old, old_warnings = compile_collecting_warnings(text)
    assert any("settotalmass" in message for message in old_warnings)  # what the rewrite removes

    inertials = explicit_inertials(text)
    assert "settotalmass" not in inertials
    new, new_warnings = compile_collecting_warnings(inertials)
    assert new_warnings == []
    assert np.array_equal(new.body_mass, old.body_mass) and np.array_equal(new.body_inertia, old.body_inertia)
    assert new.body_mass.sum() == pytest.approx(14.0, rel=1e-12)
    assert differing_arrays(old, new) == set()  # every compiled array equal, bit for bit

    rendered, rendered_warnings = compile_collecting_warnings(render_ready(text))
    assert rendered_warnings == []
    assert differing_arrays(old, rendered) == VISUAL
    floor = rendered.geom("floor").id
    assert rendered.geom_size[floor, 0] == rendered.geom_size[floor, 1] == FLOOR_HALF_SIZE
    assert rendered.stat.extent == old.stat.extent and rendered.stat.meaninertia == old.stat.meaninertia


def test_rewritten_model_steps_exactly_like_the_original():
    text = half_cheetah_xml()
    old, _ = compile_collecting_warnings(text)
    new, _ = compile_collecting_warnings(render_ready(text))
    old_data, new_data = mujoco.MjData(old), mujoco.MjData(new)
    rng = np.random.default_rng(0)
    for _ in range(300):
        old_data.ctrl[:] = new_data.ctrl[:] = rng.uniform(-1, 1, old.nu)
        mujoco.mj_step(old, old_data)
        mujoco.mj_step(new, new_data)
    assert np.array_equal(old_data.qpos, new_data.qpos) and np.array_equal(old_data.qvel, new_data.qvel)
    assert old_data.qpos[0] != 0.0


def test_text_without_settotalmass_is_left_as_is():
    text = '<mujoco><worldbody><body name="b"><geom size=".1"/></body></worldbody></mujoco>'
    assert explicit_inertials(text) == text


def test_every_registered_env_is_made_without_warnings_under_W_error(tmp_path):
    """Construct, reset and close every id with warnings as errors (a warning raised inside MuJoCo's
    compiler callback used to abort the process); only GRF and SMAX ids may be missing, when their
    packages are not installed."""
    script = textwrap.dedent(
        """
        import marl_lookahead as ml
        from marl_lookahead.optional import MissingPackageError

        for env_id in ml.list_envs():
            try:
                env = ml.make(env_id)
            except MissingPackageError:
                print("missing", env_id)
                continue
            env.reset(seed=0)
            env.close()
            print("clean", env_id)
        """
    )
    env = {**os.environ, "MARL_LOOKAHEAD_CACHE": str(tmp_path)}  # the rewritten models are built here
    result = subprocess.run(
        [sys.executable, "-W", "error", "-c", script], capture_output=True, text=True, env=env, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.split("\n")
    missing = [line.split()[1] for line in lines if line.startswith("missing")]
    assert all(env_id.split("/")[0] in ("grf", "smax") for env_id in missing), missing
    assert "clean mamujoco/HalfCheetah-2x3-v0" in lines and "clean mamujoco/CoupledHalfCheetah-1p1-v0" in lines
