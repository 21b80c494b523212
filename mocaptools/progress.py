"""The progress callback that every long operation of the library takes.

``progress(done, total)`` is called as work advances: ``done`` units so far of
``total`` expected (0 when the total is not known in advance). The library never
prints; the command line turns these calls into a progress bar.
"""

from __future__ import annotations

from typing import Callable, Optional

__all__ = ["ProgressFn"]

#: ``progress(done, total)``, or None for no progress reports.
ProgressFn = Optional[Callable[[int, int], None]]
