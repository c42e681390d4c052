"""Record an episode of trained agents as a video (the env's ``rgb_array`` rendering, imageio)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any, Mapping

import numpy as np


def record_episode(models: Mapping[str, Any], env_id: str, path: str | Path, *, deterministic: bool = True,
                   seed: int | None = 0, fps: int | None = None, max_steps: int | None = None,
                   **env_kwargs: Any) -> dict[str, Any]:
    """Play one episode with ``{agent: PPO}`` and write its frames to ``path`` (``.mp4`` or ``.gif``).

    Headless MuJoCo needs ``MUJOCO_GL=egl`` (default on Linux without a display) or ``osmesa``.
    :return: ``{"path", "frames", "return"}``.
    """
    import imageio.v2 as imageio

    import marl_lookahead as ml

    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"video path must end in .mp4 or .gif, got {str(path)!r}")
    if path.suffix.lower() == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ValueError("writing .mp4 needs imageio-ffmpeg (pip install 'marl-lookahead[video]'); "
                         "or write a .gif")

    env = ml.make(env_id, render_mode="rgb_array", **env_kwargs)
    try:
        obs, _ = env.reset(seed=seed)
        frames, total, steps = [env.render()], 0.0, 0
        while env.agents and (max_steps is None or steps < max_steps):
            actions = {agent: models[agent].predict(obs[agent], deterministic=deterministic)[0]
                       for agent in env.agents}
            obs, rewards, *_ = env.step(actions)
            total += float(next(iter(rewards.values())))
            frames.append(env.render())
            steps += 1
        fps = fps or int(env.metadata.get("render_fps", 30))
    finally:
        env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.asarray(f) for f in frames], fps=fps)
    return {"path": str(path), "frames": len(frames), "return": total}
