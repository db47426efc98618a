"""What a plain install pulls: no torch (the registry's default build brings CUDA), nothing
the package does not import."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~;\[ ]", requirement, maxsplit=1)[0].lower()


def test_runtime_dependencies_hold_no_torch():
    deps = {_name(d) for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]}
    assert not deps & {"torch", "kornia", "torchvision", "triton"}
    assert not any(d.startswith("nvidia") for d in deps)


def test_nothing_in_the_package_imports_torch():
    for folder in ("twin", "stages", "viewer"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            assert not re.search(r"^\s*(import|from)\s+(torch|kornia)\b", text, re.M), path
