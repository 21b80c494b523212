"""Tables of points (rows of ``mocap reconstruct``), checked once for all their users."""

from __future__ import annotations

from typing import Sequence

import pandas as pd

from .errors import MocapError

__all__ = ["require_columns"]


def require_columns(table, required: Sequence[str], what: str) -> pd.DataFrame:
    """Return ``table`` if it is a DataFrame holding ``required`` columns; else raise MocapError.

    ``what`` names the table in the message (a file, or "points table").

    Parameters
    ----------
    table : object
        The table to check (a pandas DataFrame, or anything a caller was given instead).
    required : sequence of str
        The column names it must hold (others may be there too).
    what : str
        The table, as the message names it.

    Returns
    -------
    pandas.DataFrame
        ``table`` itself, unchanged.

    Raises
    ------
    MocapError
        If ``table`` is not a DataFrame or lacks one of ``required``.
    """
    if not isinstance(table, pd.DataFrame):
        raise MocapError(f"Expected the {what} to be a pandas DataFrame, got {type(table).__name__}.")
    missing = [c for c in required if c not in table.columns]
    if missing:
        raise MocapError(f"Expected the {what} to have columns {list(required)}, missing {missing}; "
                         f"got {list(table.columns)}.")
    return table
