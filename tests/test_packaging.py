"""The wheel holds every package of the tree (a subpackage missing from pyproject.toml's
list would install without it, and fail only after installation) and the compiled kernels."""

import re
import tomllib
from pathlib import Path

import pytest

import mocaptools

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


def _dependency_names(requirements):
    return {re.split(r"[<>=;\[ ]", r, maxsplit=1)[0].lower(): r for r in requirements}


def test_the_build_environment_has_every_runtime_dependency():
    # the build runs the pipelines once to compile the kernels into the wheel (setup.py)
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    build = _dependency_names(pyproject["build-system"]["requires"])
    runtime = _dependency_names(pyproject["project"]["dependencies"])
    assert {name: build.get(name) for name in runtime} == runtime


def _cached_kernel_modules(package: Path) -> list[Path]:
    return sorted(p for p in package.rglob("*.py") if "__pycache__" not in p.parts
                  and re.search(r"^@njit\(.*cache=True", p.read_text(), re.MULTILINE))


def test_the_installed_package_carries_its_compiled_kernels():
    package = Path(mocaptools.__file__).resolve().parent
    if package.parent == ROOT:
        pytest.skip("mocaptools runs from the source tree (an editable install): its kernels compile on first use")
    modules = _cached_kernel_modules(package)
    assert len(modules) >= 10
    missing = [str(m.relative_to(package)) for m in modules
               if not list((m.parent / "__pycache__").glob(f"{m.stem}.*.nbi"))]
    assert missing == []
