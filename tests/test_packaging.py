"""The wheel ships every package and the problem files (pyproject lists them explicitly)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_lists_every_package_and_the_problems():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "compdesign").rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    assert set(config["packages"]) == found | {"compdesign.problems"}
    assert config["package-dir"]["compdesign.problems"] == "problems"
    assert "*.toml" in config["package-data"]["compdesign.problems"]
    assert (ROOT / "problems" / "phi.toml").is_file()
