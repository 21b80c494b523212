"""The wheel holds every package of the tree: a subpackage missing from pyproject.toml's
list would install without it, and fail only after installation."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_package_of_the_tree_is_in_pyproject():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    in_tree = {".".join(init.parent.relative_to(ROOT).parts) for init in (ROOT / "mocaptools").rglob("__init__.py")
               if "__pycache__" not in init.parts}
    in_tree.add("mocaptools.cli")                             # cli/, mapped into the package
    assert in_tree == listed
    assert setuptools["package-dir"]["mocaptools.cli"] == "cli"
    assert (ROOT / "cli" / "__init__.py").exists()
