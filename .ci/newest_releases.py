"""Fail when a dependency has a release newer than the range pyproject.toml allows (`make test-latest`).

For each requirement of marl-lookahead and of its test extra that has an upper bound, ask the package
index (`pip index versions NAME`, one look-up per package) for its newest release; print one line per
package whose newest release is outside our range, and exit 1 if any is. Widen the range in
pyproject.toml, then `make test-latest` tries the new release.
"""

from __future__ import annotations

import subprocess
import sys

from packaging.version import InvalidVersion, Version

from marl_lookahead.optional import requirements


def newest_release(name: str) -> Version | None:
    """The newest final release of ``name`` on the configured index, or None when it cannot be asked."""
    result = subprocess.run(
        [sys.executable, "-m", "pip", "index", "versions", name], capture_output=True, text=True, timeout=180
    )
    for line in result.stdout.splitlines():
        if line.startswith("Available versions:"):
            versions = []
            for text in line.split(":", 1)[1].split(","):
                try:
                    versions.append(Version(text.strip()))
                except InvalidVersion:
                    continue
            finals = [v for v in versions if not v.is_prerelease]
            return max(finals) if finals else None
    return None


def main() -> int:
    bounded = [
        r for r in (*requirements(), *requirements("test")) if any(s.operator in ("<", "<=") for s in r.specifier)
    ]
    outside = 0
    for requirement in bounded:
        newest = newest_release(requirement.name)
        if newest is None:
            print(f"{requirement.name}: could not read its releases from the index")
            outside += 1
        elif not requirement.specifier.contains(newest):
            print(
                f"{requirement.name} {newest} is released, outside our range {requirement.specifier} "
                "(pyproject.toml): widen it and run `make test-latest`"
            )
            outside += 1
    print(f"newest releases: {len(bounded) - outside} of {len(bounded)} bounded requirements are inside their ranges")
    return 1 if outside else 0


if __name__ == "__main__":
    sys.exit(main())
