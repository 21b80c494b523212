"""``benchmarks/fuzz.py`` (the small valid inputs, the mutations, the per-case limits)
as a module for the tests: ``from fuzzing import fuzz``."""

import importlib.util
import sys
from pathlib import Path


def _load():
    if "mocap_fuzz" not in sys.modules:
        path = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz.py"
        spec = importlib.util.spec_from_file_location("mocap_fuzz", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules["mocap_fuzz"] = module
        spec.loader.exec_module(module)
    return sys.modules["mocap_fuzz"]


fuzz = _load()
