"""Shared test settings: single-threaded torch and headless MuJoCo rendering."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # torch is a dependency; this only keeps env-only test runs importable
    pass
