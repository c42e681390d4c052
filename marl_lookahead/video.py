"""Record episodes of trained agents as videos (the env's ``rgb_array`` rendering, written with imageio).

Headless MuJoCo rendering needs ``MUJOCO_GL=egl`` (default here on Linux without a display) or
``osmesa`` and the matching system library; :func:`headless_gl_problem` says in one line what is missing.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_lookahead.validation import check_positive

GL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0"
_GL_PROBE = "import mujoco; c = mujoco.GLContext(16, 16); c.make_current(); c.free()"


def headless_gl_problem(timeout: float = 60.0) -> str | None:
    """None when MuJoCo can open an offscreen GL context here, else one line saying how to get one.

    The probe runs in a child process (a broken GL stack may crash instead of raising).
    """
    backend = os.environ.get("MUJOCO_GL", "egl" if sys.platform.startswith("linux") else "")
    env = {**os.environ, "MUJOCO_GL": backend} if backend else dict(os.environ)
    try:
        probe = subprocess.run(
            [sys.executable, "-c", _GL_PROBE], env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return f"MuJoCo's headless GL (MUJOCO_GL={backend}) did not start within {timeout:.0f} s"
    if probe.returncode == 0:
        return None
    last = (probe.stderr.strip().splitlines() or [f"exit status {probe.returncode}"])[-1]
    return (
        f"no headless GL for MuJoCo (MUJOCO_GL={backend or 'unset'}: {last}); on Debian/Ubuntu "
        f"`sudo apt-get install {GL_PACKAGES}` (`make demo` does this when run as root), or "
        "MUJOCO_GL=osmesa with libosmesa6"
    )


def play(
    models: Mapping[str, Any],
    env_id: str,
    *,
    deterministic: bool = True,
    seed: int | None = 0,
    max_steps: int | None = None,
    frame_every: int = 1,
    **env_kwargs: Any,
) -> tuple[list[np.ndarray], float, int, int]:
    """Play one episode with ``{agent: SB3 model}``, rendering every ``frame_every``-th step.

    :return: ``(frames (H, W, 3) uint8, return over the steps played, steps played, render_fps)``.
    """
    import marl_lookahead as ml

    check_positive("frame_every", frame_every, integer=True)
    env = ml.make(env_id, render_mode="rgb_array", **env_kwargs)
    try:
        obs, _ = env.reset(seed=seed)
        frames, total, steps = [np.asarray(env.render())], 0.0, 0
        while env.agents and (max_steps is None or steps < max_steps):
            actions = {agent: models[agent].predict(obs[agent], deterministic=deterministic)[0] for agent in env.agents}
            obs, rewards, *_ = env.step(actions)
            total += float(next(iter(rewards.values())))
            steps += 1
            if steps % frame_every == 0:
                frames.append(np.asarray(env.render()))
        fps = int(env.metadata.get("render_fps", 30))
    finally:
        env.close()
    return frames, total, steps, fps


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write ``frames`` to ``path`` (``.gif``, or ``.mp4`` with imageio-ffmpeg installed)."""
    import imageio.v2 as imageio

    path = _video_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":  # imageio's pillow plugin takes the frame duration in ms
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, list(frames), fps=fps)
    return path


def record_episode(
    models: Mapping[str, Any],
    env_id: str,
    path: str | Path,
    *,
    deterministic: bool = True,
    seed: int | None = 0,
    fps: int | None = None,
    max_steps: int | None = None,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Play one episode with ``{agent: PPO}`` and write its frames to ``path`` (``.mp4`` or ``.gif``).

    :return: ``{"path", "frames", "return"}``.
    """
    _video_path(path)  # a bad suffix fails before the episode is played
    frames, total, _, render_fps = play(
        models, env_id, deterministic=deterministic, seed=seed, max_steps=max_steps, **env_kwargs
    )
    write_video(path, frames, fps or render_fps)
    return {"path": str(path), "frames": len(frames), "return": total}


def _video_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"video path must end in .mp4 or .gif, got {str(path)!r}")
    if path.suffix.lower() == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ValueError("writing .mp4 needs imageio-ffmpeg (pip install 'marl-lookahead[video]'); or write a .gif")
    return path


def side_by_side(panels: Sequence[tuple[str, Sequence[np.ndarray]]], font_size: int = 14) -> list[np.ndarray]:
    """Frames of several videos next to each other, each under a caption bar with its title (in
    matplotlib's DejaVu Sans at ``font_size`` pixels; a title too wide for its panel is wrapped).

    Panels must have the same frame size; the shorter ones hold their last frame.
    """
    from matplotlib import font_manager
    from PIL import Image, ImageDraw, ImageFont

    if not panels:
        raise ValueError("side_by_side needs at least one (title, frames) panel")
    check_positive("font_size", font_size, integer=True)
    height, width = np.asarray(panels[0][1][0]).shape[:2]
    font = ImageFont.truetype(font_manager.findfont("DejaVu Sans"), font_size)
    wrapped = [_wrap(title, font, width - 8) for title, _ in panels]
    bar = (font_size + 4) * max(len(lines) for lines in wrapped) + 6
    captions = []
    for lines in wrapped:
        image = Image.new("RGB", (width, bar), (255, 255, 255))
        ImageDraw.Draw(image).multiline_text((4, 3), "\n".join(lines), fill=(0, 0, 0), font=font, spacing=4)
        captions.append(np.asarray(image))
    length = max(len(frames) for _, frames in panels)
    out = []
    for k in range(length):
        columns = [
            np.concatenate([caption, np.asarray(frames[min(k, len(frames) - 1)])[..., :3]])
            for caption, (_, frames) in zip(captions, panels)
        ]
        out.append(np.concatenate(columns, axis=1))
    return out


def _wrap(text: str, font: Any, width: int) -> list[str]:
    """``text`` split at spaces into lines no wider than ``width`` pixels in ``font`` (a longer word
    stays whole on its own line)."""
    lines: list[str] = []
    for word in text.split():
        if lines and font.getlength(f"{lines[-1]} {word}") <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]
