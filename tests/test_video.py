"""Video helpers: side-by-side panels, GIF timing, and the one-line answer when headless GL is missing."""

import numpy as np
import pytest
from PIL import Image

from marl_lookahead.video import headless_gl_problem, side_by_side, write_video


def test_side_by_side_captions_and_holds_the_last_frame():
    red = [np.full((20, 60, 3), (255, 0, 0), np.uint8)] * 3
    blue = [np.full((20, 60, 3), (0, 0, 255), np.uint8)] * 2
    frames = side_by_side([("left", red), ("right", blue)])
    bar = 14 + 4 + 6  # one line of the default 14-pixel font
    assert len(frames) == 3 and frames[0].shape == (bar + 20, 120, 3)
    np.testing.assert_array_equal(frames[2][bar:, 60:], blue[-1])  # the shorter panel holds its last frame
    ink_rows = np.flatnonzero((frames[0][:bar] < 128).any(axis=(1, 2)))
    assert ink_rows[-1] - ink_rows[0] >= 9  # the caption is drawn, its letters ~10 pixels tall
    with pytest.raises(ValueError, match="at least one"):
        side_by_side([])


def test_side_by_side_wraps_a_long_caption():
    frames = [np.zeros((20, 40, 3), np.uint8)]  # 32 pixels for the text: one 20-pixel word per line
    one_line = side_by_side([("ab", frames)])[0].shape[0]
    three_lines = side_by_side([("ab cd ef", frames)], font_size=20)[0].shape[0]
    assert one_line == 20 + 14 + 4 + 6 and three_lines == 20 + 3 * (20 + 4) + 6


def test_gif_is_written_at_the_given_fps(tmp_path):
    frames = [np.full((8, 8, 3), k * 40, np.uint8) for k in range(5)]
    path = write_video(tmp_path / "v.gif", frames, fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 5 and gif.info["duration"] == 100
    with pytest.raises(ValueError, match=r"must end in \.mp4 or \.gif"):
        write_video(tmp_path / "v.avi", frames, fps=10)


def test_headless_gl_works_here_and_a_missing_one_is_one_line(monkeypatch):
    assert headless_gl_problem() is None  # `make test` installs EGL (the Makefile's gl target)
    monkeypatch.setenv("MUJOCO_GL", "nonexistent-backend")
    problem = headless_gl_problem()
    assert problem.startswith("no headless GL for MuJoCo (MUJOCO_GL=nonexistent-backend: ")
    assert "sudo apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0" in problem and "\n" not in problem
