"""The packages marl-lookahead needs, the versions it supports, and the errors that say what to do.

The supported ranges are those of ``pyproject.toml``, read back from the installed package's metadata
(one source of truth). Two errors, both ``ImportError`` subclasses so ``except ImportError`` still works:

- :class:`MissingPackageError`: the package is not installed (with the install command);
- :class:`IncompatiblePackageError`: it is installed, but its version is outside the supported range or
  its API has changed (with the package, the installed version and the supported range).

The command line turns either into one line on stderr and exit status 2.
"""

from __future__ import annotations

import importlib
import os
from functools import cache
from importlib import metadata
from types import ModuleType
from typing import Any

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

DISTRIBUTION = "marl-lookahead"


class MissingPackageError(ImportError):
    """An optional package that is not installed."""

    def __init__(self, package: str, feature: str, install: str) -> None:
        super().__init__(f"{feature}: needs {package}, which is not installed; install it with {install}", name=package)
        self.package, self.feature, self.install = package, feature, install


class IncompatiblePackageError(ImportError):
    """An installed package whose version or API this release does not support."""

    def __init__(self, package: str, feature: str, installed: str, supported: str, detail: str = "") -> None:
        reason = f": {detail}" if detail else ""
        super().__init__(
            f"{feature}: needs {package}{supported}, but {package} {installed} is installed{reason}; "
            f"install a supported version with `pip install '{package}{supported}'`",
            name=package,
        )
        self.package, self.feature, self.installed, self.supported = package, feature, installed, supported


@cache
def requirements(extra: str | None = None) -> tuple[Requirement, ...]:
    """marl-lookahead's requirements: the core ones (``extra=None``) or those of one extra."""
    found = []
    for line in metadata.requires(DISTRIBUTION) or ():
        requirement = Requirement(line)
        marker = requirement.marker
        if extra is None and marker is None:
            found.append(requirement)
        elif extra is not None and marker is not None and marker.evaluate({"extra": extra}):
            found.append(requirement)
    if extra is not None and not found:
        raise ValueError(f"{DISTRIBUTION} has no extra {extra!r}; its extras: {sorted(extras())}")
    return tuple(found)


def extras() -> list[str]:
    """The names of marl-lookahead's extras (``test``, ``mpe``, ``smax``, ...)."""
    return sorted(metadata.metadata(DISTRIBUTION).get_all("Provides-Extra") or [])


def supported(package: str) -> str:
    """The version range marl-lookahead supports for ``package`` (e.g. ``">=1.1,<1.3"``; ``""``: any)."""
    name = canonicalize_name(package)
    for extra in (None, *extras()):
        for requirement in requirements(extra):
            if canonicalize_name(requirement.name) == name:  # lower bounds first: ">=1.0,<1.3"
                return ",".join(sorted(map(str, requirement.specifier), key=lambda s: (s[0] != ">", s)))
    raise ValueError(f"{package!r} is not a requirement of {DISTRIBUTION}")


def installed_version(package: str) -> str | None:
    """The installed version of the distribution ``package``, or None when it is not installed."""
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def check(package: str, feature: str, install: str, supported_range: str | None = None) -> str:
    """The installed version of ``package``, checked against its supported range.

    :param feature: what needs it, for the message (e.g. ``"mpe/simple_spread-v4"``).
    :param install: how to install it, for the message (e.g. ``"`pip install 'marl-lookahead[mpe]'`"``).
    :param supported_range: a narrower range than :func:`supported` (default: that one).
    :raises MissingPackageError: not installed.
    :raises IncompatiblePackageError: installed with a version outside the range.
    """
    version = installed_version(package)
    if version is None:
        raise MissingPackageError(package, feature, install)
    specifier = supported(package) if supported_range is None else supported_range
    requirement = Requirement(f"{package}{specifier}")
    if not requirement.specifier.contains(Version(version), prereleases=True):
        raise IncompatiblePackageError(package, feature, version, specifier, "outside the supported range")
    return version


def import_module(
    module: str, package: str, feature: str, install: str, supported_range: str | None = None
) -> ModuleType:
    """``import module`` from the distribution ``package`` after :func:`check`; an import that fails
    although the package is installed in a supported version raises :class:`IncompatiblePackageError`."""
    version = check(package, feature, install, supported_range)
    try:
        return importlib.import_module(module)
    except ImportError as error:
        specifier = supported(package) if supported_range is None else supported_range
        raise IncompatiblePackageError(
            package, feature, version, specifier, f"{type(error).__name__}: {error}"
        ) from error


def init_ray(address: str | None = None, num_cpus: int | None = None) -> Any:
    """``ray``, initialized: the running one, else the cluster at ``address`` (or ``RAY_ADDRESS``),
    else an embedded single-node Ray with ``num_cpus`` CPUs and no dashboard."""
    ray = import_module("ray", "ray", "Ray (sweeps, the 'ray' vector backend)", "`pip install 'marl-lookahead[ray]'`")
    if not ray.is_initialized():
        address = address or os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    return ray
