"""The one positive-number argument check every module uses (envs, model, algos, checkpoints, video).

It lives at the package root and imports nothing of the package, so every layer may import it.
"""

from __future__ import annotations

import numpy as np


def check_positive(name: str, value: float | None, integer: bool = False, none_ok: bool = False) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is a positive finite number.

    :param integer: require an int (Python or numpy; bools are rejected either way).
    :param none_ok: also allow ``None`` (the message then says so).
    """
    if none_ok and value is None:
        return
    kind = "int" if integer else "number"
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    if isinstance(value, bool) or not ok or not value > 0 or not np.isfinite(value):
        allowed = f"a positive finite {kind}" + (" or None" if none_ok else "")
        raise ValueError(f"{name}={value!r} is not allowed; it must be {allowed}")
