"""Multi-Agent MuJoCo: Gymnasium v5 robots whose joints are split among cooperating agents.

>>> from marl_lookahead.envs.mamujoco import parallel_env
>>> env = parallel_env("HalfCheetah", "2x3")
>>> observations, infos = env.reset(seed=0)

``SCENARIOS`` maps each robot to its agent_confs (the ManySegment robots take any ``"NxK"``);
``REGISTERED_CONFS`` lists the ``(scenario, agent_conf)`` pairs published as
``mamujoco/{scenario}-{agent_conf}-v0``.

Rendering headless: on Linux without a display, ``MUJOCO_GL`` defaults to ``egl`` (set it to
``osmesa`` where EGL is missing).
"""

import os
import sys

if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")

from marl_lookahead.envs.mamujoco.env import MaMuJoCoEnv, parallel_env  # noqa: E402
from marl_lookahead.envs.mamujoco.scenarios import REGISTERED_CONFS, SCENARIOS  # noqa: E402

__all__ = ["MaMuJoCoEnv", "REGISTERED_CONFS", "SCENARIOS", "parallel_env"]
