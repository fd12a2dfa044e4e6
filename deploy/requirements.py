"""Print the requirements pyproject.toml names, one a line, for the images' dependency layer:
``python deploy/requirements.py [EXTRA...]`` gives the build requirements, the base dependencies (the
worker's) and those of each EXTRA (e.g. ``trainer``). The Dockerfiles install these before copying the
source, so an edit to the code rebuilds only the layer that installs the package itself (``--no-deps``).
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def requirements(extras: list[str], pyproject: Path = PYPROJECT) -> list[str]:
    meta = tomllib.loads(pyproject.read_text())
    out = list(meta["build-system"]["requires"]) + list(meta["project"]["dependencies"])
    optional = meta["project"].get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            raise SystemExit(f"requirements.py: no extra {extra!r} in {pyproject} (there are: {', '.join(optional)})")
        out += optional[extra]
    return list(dict.fromkeys(out))


if __name__ == "__main__":
    print("\n".join(requirements(sys.argv[1:])))
