"""The wheel lists its packages by hand (pyproject.toml); every package in the tree must be there."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_in_the_tree_is_listed_in_pyproject():
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(init.parent.relative_to(ROOT).parts)
        for top in ("dip_core", "labeler")
        for init in (ROOT / top).rglob("__init__.py")
    }
    missing = sorted(found - listed)
    assert not missing, (
        f"pyproject.toml [tool.setuptools] packages lacks {missing}: a wheel would not ship them"
    )
    assert not sorted(listed - found), (
        f"pyproject.toml lists packages that do not exist: {sorted(listed - found)}"
    )
