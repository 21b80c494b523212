"""The build's one step beyond pyproject.toml: the wheel carries the compiled kernels.

After the sources are copied into the build folder, ``python -m
mocaptools.precompile`` runs on that copy, so numba's cache (``__pycache__``
beside each source, keyed by the source's contents, numba's version and this
processor) is packed into the wheel and no command compiles on its first run.
Set ``MOCAPTOOLS_PRECOMPILE=0`` to build without them (a wheel for other
machines); a failure of the step only warns, and the kernels then compile on
first use as before.
"""

import os
import pathlib
import subprocess
import sys
import tempfile

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildWithKernels(build_py):
    """``build_py``, then the kernels compiled into the built package's caches."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        # whatever an earlier build of this tree left in the build folder: the wheel carries this build's only
        for path in pathlib.Path(self.build_lib, "mocaptools").rglob("*"):
            if path.suffix in (".nbi", ".nbc"):
                path.unlink()
        if os.environ.get("MOCAPTOOLS_PRECOMPILE", "1") == "0":
            return
        env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE")}
        # before the build environment's own path (pip's isolated environment is found through it)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [os.path.abspath(self.build_lib), env.get("PYTHONPATH")]))
        env["MPLBACKEND"] = "Agg"
        with tempfile.TemporaryDirectory(prefix="mocaptools-precompile-") as work:
            done = subprocess.run([sys.executable, "-m", "mocaptools.precompile", work], env=env, cwd=work)
        if done.returncode != 0:
            print("warning: the kernels could not be compiled ahead of time; they compile on first use",
                  file=sys.stderr)


setup(cmdclass={"build_py": BuildWithKernels})
