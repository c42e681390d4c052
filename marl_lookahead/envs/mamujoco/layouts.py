"""What each entry of a single-agent Gymnasium v5 observation is, as a list of quantities.

These describe ``env._get_obs()`` exactly (tests check it against the env after random steps), so
that agents' observations can be found in it by matching quantities.
"""

from __future__ import annotations

from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from marl_lookahead.envs.mamujoco.quantities import BODY_FIELD_WIDTH, ModelIndex, Quantity

# Order of the blocks in v5 observations that declare ``observation_structure``.
_STRUCTURE_ORDER = ("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")


def structured_layout(
    env: MujocoEnv, index: ModelIndex, qvel_clip: tuple[float, float] | None = None
) -> list[Quantity]:
    """Layout from ``env.observation_structure`` (HalfCheetah, Ant, Hopper, Walker2d, Humanoid,
    HumanoidStandup, Swimmer): qpos after the skipped root entries, qvel (clipped by Hopper and
    Walker2d), then the per-body blocks without the world body and qfrc_actuator without the root
    dofs. Ant clips cfrc_ext to its ``contact_force_range``."""
    structure = env.observation_structure
    cfrc_clip = getattr(env, "_contact_force_range", None)
    if cfrc_clip is not None:
        cfrc_clip = (float(cfrc_clip[0]), float(cfrc_clip[1]))
    layout: list[Quantity] = []
    for field in _STRUCTURE_ORDER:
        size = structure.get(field, 0)
        if field == "qpos":
            start = structure["skipped_qpos"]
        elif field in BODY_FIELD_WIDTH:
            start = BODY_FIELD_WIDTH[field]  # row 0 is the world body
        elif field == "qfrc_actuator":
            start = env.model.nv - size
        else:
            start = 0
        clip = qvel_clip if field == "qvel" else cfrc_clip if field == "cfrc_ext" else None
        layout += [Quantity(field, i, clip=clip) for i in range(start, start + size)]
    return layout


def reacher_layout(env: MujocoEnv, index: ModelIndex) -> list[Quantity]:
    """Reacher-v5: cos and sin of the two arm angles, target qpos, arm qvel, fingertip - target (x, y)."""
    arm = [index.qpos("joint0")[0], index.qpos("joint1")[0]]
    target = index.qpos("target_x") + index.qpos("target_y")
    fingertip, goal = index.body_id("fingertip"), index.body_id("target")
    return (
        [Quantity("qpos", a, fn="cos") for a in arm]
        + [Quantity("qpos", a, fn="sin") for a in arm]
        + [Quantity("qpos", a) for a in target]
        + [Quantity("qvel", index.dofs(j)[0]) for j in ("joint0", "joint1")]
        + [Quantity("xpos", 3 * fingertip + j, minus=3 * goal + j) for j in range(2)]
    )


def pusher_layout(env: MujocoEnv, index: ModelIndex) -> list[Quantity]:
    """Pusher-v5: the seven arm qpos and qvel, then the positions of tips_arm, object and goal."""
    bodies = [index.body_id(name) for name in ("tips_arm", "object", "goal")]
    return (
        [Quantity("qpos", a) for a in range(7)]
        + [Quantity("qvel", a) for a in range(7)]
        + [Quantity("xpos", 3 * body + j) for body in bodies for j in range(3)]
    )


def own_layout(env: MujocoEnv, index: ModelIndex) -> list[Quantity]:
    """Layout of our own envs, which publish it as ``env.observation_quantities``."""
    return list(env.observation_quantities)
