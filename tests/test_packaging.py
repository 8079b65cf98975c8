"""What a wheel holds: the packages that pyproject lists. An installed pds (the Docker image,
`pip install .`) has only those, while the editable install of `make` finds every folder, so a
package missing from the list passes every other test and fails only where pds is installed."""

from __future__ import annotations

import tomllib
from pathlib import Path

from tests.conftest import REPO_ROOT

SETUPTOOLS = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def packages_in(package_dir: dict[str, str], root: Path) -> set[str]:
    """Every package under the folders of `package_dir` (a folder with an __init__.py)."""
    found = set()
    for name, folder in package_dir.items():
        for init in (root / folder).rglob("__init__.py"):
            relative = init.parent.relative_to(root / folder).parts
            found.add(".".join([name, *relative]))
    return found


def folder_of(package: str, package_dir: dict[str, str], root: Path) -> Path:
    """Where `package` lives, by the mapping of `package_dir`."""
    for name, folder in package_dir.items():
        if package == name or package.startswith(name + "."):
            return root / folder / Path(*package[len(name) :].lstrip(".").split(".") or [""])
    raise KeyError(package)


def test_every_package_is_listed_for_the_wheel() -> None:
    listed = set(SETUPTOOLS["packages"])
    found = packages_in(SETUPTOOLS["package-dir"], REPO_ROOT)
    assert found - listed == set(), "add to [tool.setuptools] packages in pyproject.toml"
    # Listed without an __init__.py: folders of data files, each with its package data.
    data_only = listed - found
    assert data_only <= set(SETUPTOOLS["package-data"]), "listed, but no such package"
    for package in data_only:
        folder = folder_of(package, SETUPTOOLS["package-dir"], REPO_ROOT)
        patterns = SETUPTOOLS["package-data"][package]
        assert any(next(folder.glob(pattern), None) for pattern in patterns), package


def test_a_package_left_out_is_caught(tmp_path: Path) -> None:
    (tmp_path / "server" / "walking").mkdir(parents=True)
    (tmp_path / "server" / "__init__.py").write_text("")
    (tmp_path / "server" / "walking" / "__init__.py").write_text("")
    found = packages_in({"pds.server": "server"}, tmp_path)
    assert found - {"pds.server"} == {"pds.server.walking"}
