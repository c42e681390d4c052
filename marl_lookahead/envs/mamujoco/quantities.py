"""Named scalars of a MuJoCo simulation and a vectorized reader for them.

A :class:`Quantity` names one float of ``MjData`` (``qpos[3]``, ``cfrc_ext[5, 2]``, ``sin(qpos[0])``,
...). Observations are lists of quantities; the env matches them against the quantities of the
single-agent observation and reads the rest (the "extras") itself each step with a
:class:`QuantityReader`.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

# Row width of the per-body MjData arrays that observations use.
BODY_FIELD_WIDTH = {"cinert": 10, "cvel": 6, "cfrc_ext": 6, "xpos": 3}


@dataclass(frozen=True)
class Quantity:
    """``clip(fn(field.flat[index] - field.flat[minus]))``, each step optional.

    ``field`` is an ``MjData`` attribute (``"ten_J"`` is read as the dense ``(ntendon, nv)`` matrix),
    ``fn`` is ``None``, ``"sin"`` or ``"cos"``, ``clip`` a ``(low, high)`` pair.
    """

    field: str
    index: int
    fn: str | None = None
    clip: tuple[float, float] | None = None
    minus: int | None = None

    def clipped(self, bounds: tuple[float, float] | None) -> Quantity:
        """This quantity clipped to ``bounds`` (unchanged when ``bounds`` is None or it is clipped)."""
        if bounds is None or self.clip is not None:
            return self
        return Quantity(self.field, self.index, self.fn, (float(bounds[0]), float(bounds[1])), self.minus)


def field_array(model: mujoco.MjModel, data: mujoco.MjData, field: str) -> np.ndarray:
    """The flat float array behind ``field`` (a view where MuJoCo stores it densely)."""
    if field == "ten_J":
        return dense_tendon_jacobian(model, data).reshape(-1)
    return getattr(data, field).reshape(-1)


def dense_tendon_jacobian(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``ten_J`` as a dense ``(ntendon, nv)`` array (MuJoCo >= 3.6 stores it sparse)."""
    if not hasattr(model, "ten_J_colind"):
        return data.ten_J.reshape(model.ntendon, model.nv)
    dense = np.zeros((model.ntendon, model.nv))
    for row in range(model.ntendon):
        start, count = model.ten_J_rowadr[row], model.ten_J_rownnz[row]
        dense[row, model.ten_J_colind[start : start + count]] = data.ten_J[start : start + count]
    return dense


class QuantityReader:
    """Reads a fixed list of quantities from ``MjData`` with one gather per (field, transform)."""

    def __init__(self, quantities: Sequence[Quantity]):
        groups: dict[tuple, list[tuple[int, Quantity]]] = defaultdict(list)
        for position, quantity in enumerate(quantities):
            key = (quantity.field, quantity.fn, quantity.clip, quantity.minus is not None)
            groups[key].append((position, quantity))
        self.size = len(quantities)
        self._groups = [
            (
                field,
                fn,
                clip,
                as_slice([q.index for _, q in members]),
                np.array([q.minus for _, q in members], dtype=np.int64) if has_minus else None,
                as_slice([p for p, _ in members]),
            )
            for (field, fn, clip, has_minus), members in groups.items()
        ]

    @property
    def fields(self) -> list[str]:
        """The ``MjData`` fields the quantities read (``"ten_J"`` as the dense matrix)."""
        return list(dict.fromkeys(group[0] for group in self._groups))

    def read(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """The quantities' current values, shape ``(len(quantities),)`` float64."""
        return self._gather(lambda field: field_array(model, data, field), np.empty(self.size))

    def read_batch(self, fields: dict[str, np.ndarray]) -> np.ndarray:
        """The quantities of ``B`` copies, ``(B, len(quantities))``, from ``{field: (B, size)}`` arrays of
        the flat fields (the same numbers :meth:`read` gives each copy)."""
        batch = len(next(iter(fields.values())))
        return self._gather(fields.__getitem__, np.empty((batch, self.size)))

    def _gather(self, field: Callable[[str], np.ndarray], out: np.ndarray) -> np.ndarray:
        for name, fn, clip, index, minus, positions in self._groups:
            array = field(name)
            values = array[..., index] if minus is None else array[..., index] - array[..., minus]
            if fn is not None:
                values = np.sin(values) if fn == "sin" else np.cos(values)
            if clip is not None:
                values = np.clip(values, clip[0], clip[1])
            out[..., positions] = values
        return out


def as_slice(indices: list[int]) -> slice | np.ndarray:
    """A run of consecutive indices as a slice (a view instead of a gather), else an int64 array."""
    if indices == list(range(indices[0], indices[0] + len(indices))):
        return slice(indices[0], indices[0] + len(indices))
    return np.array(indices, dtype=np.int64)


class ModelIndex:
    """Resolves joint, body and actuator names of a compiled model to ``MjData`` addresses."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self._actuator_of_joint = {
            int(model.actuator_trnid[a, 0]): a
            for a in range(model.nu)
            if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        }

    def joint_id(self, name: str) -> int:
        """Id of joint ``name``; ValueError listing the model's joints when it does not exist."""
        joint = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint < 0:
            names = [self.model.joint(j).name for j in range(self.model.njnt)]
            raise ValueError(f"the model has no joint {name!r}; its joints are {names}")
        return joint

    def body_id(self, body: str | int) -> int:
        """Id of a body given by name or id."""
        if isinstance(body, int):
            return body
        found = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
        if found < 0:
            raise ValueError(f"the model has no body {body!r}")
        return found

    def qpos(self, joint: str) -> list[int]:
        """``qpos`` addresses of a joint; a free joint's x and y are left out (never observed)."""
        j = self.joint_id(joint)
        start = int(self.model.jnt_qposadr[j])
        if self.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            return list(range(start + 2, start + 7))
        return list(range(start, start + _QPOS_WIDTH[int(self.model.jnt_type[j])]))

    def dofs(self, joint: str) -> list[int]:
        """``qvel`` (degree-of-freedom) addresses of a joint."""
        j = self.joint_id(joint)
        start = int(self.model.jnt_dofadr[j])
        return list(range(start, start + _DOF_WIDTH[int(self.model.jnt_type[j])]))

    def actuator(self, joint: str) -> int | None:
        """Index of the actuator driving ``joint`` (None when no actuator does)."""
        return self._actuator_of_joint.get(self.joint_id(joint))


_QPOS_WIDTH = {
    int(mujoco.mjtJoint.mjJNT_FREE): 7,
    int(mujoco.mjtJoint.mjJNT_BALL): 4,
    int(mujoco.mjtJoint.mjJNT_SLIDE): 1,
    int(mujoco.mjtJoint.mjJNT_HINGE): 1,
}
_DOF_WIDTH = {
    int(mujoco.mjtJoint.mjJNT_FREE): 6,
    int(mujoco.mjtJoint.mjJNT_BALL): 3,
    int(mujoco.mjtJoint.mjJNT_SLIDE): 1,
    int(mujoco.mjtJoint.mjJNT_HINGE): 1,
}
