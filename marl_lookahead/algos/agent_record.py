"""Each agent's SB3 model as JSON plus tensors, so that loading a checkpoint executes no code from it.

An SB3 zip stores the model's settings in its ``data`` entry, where everything that is not plain JSON
(policy class, spaces, schedules) is cloudpickled: ``PPO.load`` runs whatever a crafted zip put there.
:func:`agent_record` writes those settings as JSON instead, naming classes only from an allow-list
(:func:`allowed_classes`: the SB3 / sb3-contrib policies and rollout buffers, the ``torch.nn`` modules,
``torch.optim`` optimizers and SB3's feature extractors) and spaces by their parameters.
:func:`rebuild_agent` builds the model from that record the way ``PPO.load`` does and reads the
weights and optimizer state from the zip's ``.pth`` entries with ``torch.load(weights_only=True)``;
the zip's ``data`` entry is never read. The zips stay loadable with ``PPO.load`` for SB3 users.
"""

from __future__ import annotations

import functools
import io
import json
import os
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule

from marl_lookahead.algos.utils import from_json, to_json

AGENT_CLASSES = {"PPO": PPO, "MaskablePPO": MaskablePPO}
AGENTS_FILE = "agents.json"
RECORD_FORMAT = 1
# Rebuilt by ``_setup_model`` from the recorded settings (``lr_schedule`` from ``learning_rate``).
_REBUILT = ("lr_schedule",)


class UnsafeCheckpointError(ValueError):
    """A checkpoint whose agents can only be loaded by unpickling their SB3 zips (no JSON record:
    written by an older version, or holding settings JSON cannot express); ``trust_pickle=True`` (CLI:
    ``--trust-pickle``) loads it that way."""


class UnrecordableError(TypeError):
    """A model setting with no JSON form (a custom schedule, class or object)."""


@functools.cache
def allowed_classes() -> dict[str, type]:
    """``{"module.QualName": class}`` of every class a record may name."""
    from sb3_contrib.common.maskable.buffers import MaskableDictRolloutBuffer, MaskableRolloutBuffer
    from stable_baselines3.common import torch_layers
    from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
    from torch import nn, optim

    found = [*(v for cls in AGENT_CLASSES.values() for v in cls.policy_aliases.values())]
    found += [RolloutBuffer, DictRolloutBuffer, MaskableRolloutBuffer, MaskableDictRolloutBuffer]
    found += [v for v in vars(nn).values() if isinstance(v, type) and issubclass(v, nn.Module)]
    found += [v for v in vars(optim).values() if isinstance(v, type) and issubclass(v, optim.Optimizer)]
    found += [
        v
        for v in vars(torch_layers).values()
        if isinstance(v, type) and issubclass(v, torch_layers.BaseFeaturesExtractor)
    ]
    return {_qualified(cls): cls for cls in found}


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


# ---------------------------------------------------------------------- JSON forms of settings
def encode(value: Any, key: str = "") -> Any:
    """``value`` as JSON: plain values, lists, str-keyed dicts, numpy values (:func:`to_json`),
    tuples, allowed classes (``{"__class__": name}``), spaces (``{"__space__": ...}``) and constant
    schedules (``{"__constant__": x}``). Anything else raises :class:`UnrecordableError` naming ``key``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (np.ndarray, np.generic)):
        return to_json(value)
    if isinstance(value, type):
        name = _qualified(value)
        if allowed_classes().get(name) is not value:
            raise UnrecordableError(f"{key}: the class {name} is not one a record may name")
        return {"__class__": name}
    if isinstance(value, spaces.Space):
        return {"__space__": _encode_space(value, key)}
    if isinstance(value, (FloatSchedule, ConstantSchedule)):
        inner = value.value_schedule if isinstance(value, FloatSchedule) else value
        if isinstance(inner, ConstantSchedule):
            return {"__constant__": float(inner.val)}
        raise UnrecordableError(f"{key}: the schedule {inner!r} is not a constant")
    if isinstance(value, (list, tuple)):
        items = [encode(item, f"{key}[{k}]") for k, item in enumerate(value)]
        return items if isinstance(value, list) else {"__tuple__": items}
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: encode(v, f"{key}.{k}" if key else k) for k, v in value.items()}
    raise UnrecordableError(f"{key}: a {type(value).__name__} has no JSON form ({value!r:.60})")


def decode(value: Any) -> Any:
    """Invert :func:`encode`; a class outside :func:`allowed_classes` raises ``ValueError``."""
    if isinstance(value, list):
        return [decode(item) for item in value]
    if not isinstance(value, dict):
        return value
    if "__class__" in value:
        name = value["__class__"]
        if name not in allowed_classes():
            raise ValueError(f"the record names the class {name!r}, which is not allowed")
        return allowed_classes()[name]
    if "__space__" in value:
        return _decode_space(value["__space__"])
    if "__constant__" in value:
        return ConstantSchedule(float(value["__constant__"]))
    if "__tuple__" in value:
        return tuple(decode(item) for item in value["__tuple__"])
    if "__array__" in value:
        return from_json(value)
    return {k: decode(v) for k, v in value.items()}


def _encode_space(space: spaces.Space, key: str) -> dict[str, Any]:
    if isinstance(space, spaces.Box):
        return {"type": "Box", "low": to_json(space.low), "high": to_json(space.high), "dtype": space.dtype.str}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": to_json(space.nvec), "start": to_json(space.start)}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": to_json(np.asarray(space.n))}
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: _encode_space(s, f"{key}.{k}") for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Tuple):
        return {"type": "Tuple", "spaces": [_encode_space(s, key) for s in space.spaces]}
    raise UnrecordableError(f"{key}: the space {space!r:.60} has no JSON form")


def _decode_space(record: dict[str, Any]) -> spaces.Space:
    kind = record.get("type")
    if kind == "Box":
        return spaces.Box(from_json(record["low"]), from_json(record["high"]), dtype=np.dtype(record["dtype"]))
    if kind == "Discrete":
        return spaces.Discrete(int(record["n"]), start=int(record["start"]))
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(from_json(record["nvec"]), start=from_json(record["start"]))
    if kind == "MultiBinary":
        n = from_json(record["n"])
        return spaces.MultiBinary(n.tolist() if n.ndim else int(n))
    if kind == "Dict":
        return spaces.Dict({k: _decode_space(s) for k, s in record["spaces"].items()})
    if kind == "Tuple":
        return spaces.Tuple([_decode_space(s) for s in record["spaces"]])
    raise ValueError(f"the record holds a space of unknown type {kind!r}")


# ---------------------------------------------------------------------- records and models
def agent_record(model: BaseAlgorithm) -> dict[str, Any]:
    """The JSON record of ``model``: its class name, policy class and the settings SB3's ``save``
    puts in the zip's ``data`` entry (minus :data:`_REBUILT`), encoded by :func:`encode`.

    :raises UnrecordableError: a setting has no JSON form.
    """
    name = type(model).__name__
    if AGENT_CLASSES.get(name) is not type(model):
        raise UnrecordableError(f"the agent class {_qualified(type(model))} is not one of {list(AGENT_CLASSES)}")
    data = model.__dict__.copy()
    excluded = set(model._excluded_save_params()) | set(_REBUILT)
    excluded |= {name.split(".")[0] for names in model._get_torch_save_params() for name in names}
    settings = {key: value for key, value in data.items() if key not in excluded}
    return {"class": name, "data": encode(settings)}


def rebuild_agent(record: dict[str, Any], zip_path: str | os.PathLike, device: str = "cpu") -> BaseAlgorithm:
    """The model of :func:`agent_record`'s ``record`` with the weights and optimizer state of the SB3
    zip ``zip_path``, built as ``PPO.load`` builds it (``_setup_model``, then ``set_parameters``).

    :raises ValueError: the record or the zip's tensors cannot be read (a ``.pth`` entry that needs
        more than ``torch.load(weights_only=True)`` is refused, not run).
    """
    if record.get("class") not in AGENT_CLASSES:
        raise ValueError(f"{zip_path}: agent class {record.get('class')!r} is not one of {list(AGENT_CLASSES)}")
    cls = AGENT_CLASSES[record["class"]]
    data = decode(record["data"])
    if not isinstance(data, dict) or "policy_class" not in data:
        raise ValueError(f"{zip_path}: the agent record has no policy_class")
    for key in ("observation_space", "action_space"):
        if not isinstance(data.get(key), spaces.Space):
            raise ValueError(f"{zip_path}: the agent record has no {key}")
    data.get("policy_kwargs", {}).pop("device", None)
    params, variables = read_tensors(zip_path, device)
    model = cls(policy=data["policy_class"], env=None, device=device, _init_setup_model=False)
    model.__dict__.update(data)
    model._setup_model()
    model.set_parameters(params, exact_match=True, device=device)
    for name, tensor in (variables or {}).items():
        if tensor is not None:
            _get_nested(model, name).data = tensor.data
    if model.use_sde:
        model.policy.reset_noise()
    return model


def read_tensors(zip_path: str | os.PathLike, device: str = "cpu") -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``(state dicts by name, pytorch_variables)`` of an SB3 zip, read from its ``.pth`` entries only
    (``torch.load(weights_only=True)``: tensors and plain containers, never code)."""
    params: dict[str, Any] = {}
    variables = None
    try:
        with zipfile.ZipFile(zip_path) as archive:
            for name in archive.namelist():
                if not name.endswith(".pth"):
                    continue
                content = io.BytesIO(archive.read(name))
                try:
                    value = th.load(content, map_location=device, weights_only=True)
                except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as error:
                    first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
                    raise ValueError(
                        f"{zip_path}: {name} is not a plain tensor file (torch.load(weights_only=True) refused "
                        f"it: {first})"
                    ) from None
                if name in ("pytorch_variables.pth", "tensors.pth"):
                    variables = value
                else:
                    params[Path(name).stem] = value
    except (zipfile.BadZipFile, OSError) as error:
        raise ValueError(f"{zip_path} is not a readable SB3 zip: {error}") from None
    return params, variables


def _get_nested(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


# ---------------------------------------------------------------------- a checkpoint's agents
def write_agents(models: dict[str, BaseAlgorithm], folder: Path) -> None:
    """``<agent>.zip`` per agent (plain SB3) and :data:`AGENTS_FILE`, their records; an agent with a
    setting JSON cannot express is listed under ``unrecordable``, with a warning (loading it needs
    ``trust_pickle``)."""
    records, unrecordable = {}, {}
    for agent, model in models.items():
        model.save(folder / f"{agent}.zip")
        try:
            records[agent] = agent_record(model)
        except UnrecordableError as error:
            unrecordable[agent] = str(error)
            warnings.warn(
                f"{agent}'s settings have no JSON record ({error}): loading this checkpoint will need "
                "trust_pickle=True (it then unpickles the SB3 zip)",
                stacklevel=4,
            )
    document = {"format": RECORD_FORMAT, "agents": records, "unrecordable": unrecordable}
    (folder / AGENTS_FILE).write_text(json.dumps(document, indent=1))


def load_agents(
    folder: Path, agents: list[str], classes: dict[str, str], device: str = "cpu", trust_pickle: bool = False
) -> dict[str, BaseAlgorithm]:
    """The agents of a checkpoint folder, rebuilt from :data:`AGENTS_FILE` (no unpickling).

    :param classes: ``{agent: "PPO" | "MaskablePPO"}`` for ``trust_pickle`` loads.
    :param trust_pickle: load an agent without a record with ``PPO.load`` (unpickles its zip).
    :raises UnsafeCheckpointError: an agent has no record and ``trust_pickle`` is False.
    """
    document = json.loads((folder / AGENTS_FILE).read_text()) if (folder / AGENTS_FILE).is_file() else {}
    if document and document.get("format") != RECORD_FORMAT:
        raise ValueError(f"{folder / AGENTS_FILE}: format {document.get('format')!r} is not {RECORD_FORMAT}")
    records, unrecordable = document.get("agents", {}), document.get("unrecordable", {})
    models = {}
    for agent in agents:
        zip_path = folder / f"{agent}.zip"
        if agent in records:
            models[agent] = rebuild_agent(records[agent], zip_path, device)
            continue
        if not trust_pickle:
            why = (
                f"{agent}'s settings have no JSON record ({unrecordable[agent]})"
                if agent in unrecordable
                else f"it has no {AGENTS_FILE} (written by an older version)"
            )
            raise UnsafeCheckpointError(
                f"checkpoint {folder}: {why}, so its agents load only by unpickling their SB3 zips, which runs "
                "any code a crafted zip holds; if you trust where it came from, pass --trust-pickle "
                "(Python: trust_pickle=True)"
            )
        models[agent] = AGENT_CLASSES[classes.get(agent, "PPO")].load(zip_path, device=device)
    return models
