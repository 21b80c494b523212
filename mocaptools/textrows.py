"""Delimited text rows of numbers, formatted for whole arrays at a time.

This module owns the text of the CSV and TRC marker files
(:mod:`mocaptools.markerfiles`): :func:`format_rows` writes columns of integers,
booleans and fixed-point floats as ``'%d'`` / ``'%.{decimals}f'`` would, with
numpy over all the rows of a chunk instead of Python per cell, a few megabytes of
text at a time.
"""

from __future__ import annotations

from typing import Iterator, NamedTuple, Optional, Sequence

import numpy as np

__all__ = ["TextColumn", "format_rows"]

_POW10 = 10 ** np.arange(19, dtype=np.int64)
#: Bytes of text assembled at a time by :func:`format_rows`.
_TEXT_BYTES = 2 << 20


class TextColumn(NamedTuple):
    """One column of :func:`format_rows`.

    Attributes
    ----------
    values : ndarray, shape (n,)
        Integers, booleans or floats.
    decimals : int or None
        Floats are written ``'%.{decimals}f'``; None for integers and booleans.
    """

    values: np.ndarray
    decimals: Optional[int]


class _Text(NamedTuple):
    """Characters of a piece of every row and the ones kept (the rest is left out)."""

    chars: np.ndarray  # (n, w) uint8, ASCII
    keep: np.ndarray   # (n, w) bool


def _digits(values: np.ndarray, min_digits: int) -> _Text:
    """Decimal digits of non-negative integers, right-aligned; leading zeros beyond
    ``min_digits`` not kept."""
    width = max(min_digits, len(str(int(values.max()))) if values.size else 1)
    chars = ((values[:, None] // _POW10[:width][::-1]) % 10).astype(np.uint8)
    chars += ord("0")
    n_digits = 1 + (values[:, None] >= _POW10[1:width]).sum(axis=1)
    keep = np.arange(width) >= (width - np.maximum(n_digits, min_digits))[:, None]
    return _Text(chars, keep)


def _text_column(values: np.ndarray, decimals: int | None, missing: bytes = b"") -> list[_Text]:
    """The pieces of one column: integers (``decimals`` None), booleans (``True``/``False``)
    or fixed-point floats (``'%.{decimals}f'``, ``missing`` if not finite)."""
    n = len(values)
    if values.dtype == bool:
        true, false = np.frombuffer(b"True ", np.uint8), np.frombuffer(b"False", np.uint8)
        chars = np.where(values[:, None], true, false)
        keep = np.ones((n, 5), bool)
        keep[:, 4] = ~values
        return [_Text(chars, keep)]
    if decimals is None:
        values = values.astype(np.int64, copy=False)
        digits = _digits(np.abs(values), 1)
        negative, finite = values < 0, None
    else:
        finite = np.isfinite(values)
        scaled = np.rint(np.abs(np.where(finite, values, 0.0)) * 10.0**decimals).astype(np.int64)
        digits = _digits(scaled, decimals + 1)
        negative = (values < 0) & (scaled > 0)
    sign = _Text(np.full((n, 1), ord("-"), np.uint8), negative[:, None])
    if decimals:
        split = digits.chars.shape[1] - decimals
        dot = _Text(np.full((n, 1), ord("."), np.uint8), np.ones((n, 1), bool))
        whole = _Text(digits.chars[:, :split], digits.keep[:, :split])
        pieces = [sign, whole, dot, _Text(digits.chars[:, split:], digits.keep[:, split:])]
    else:
        pieces = [sign, digits]
    if finite is not None and not finite.all():
        pieces = [_Text(p.chars, p.keep & finite[:, None]) for p in pieces]
        if missing:
            text = np.frombuffer(missing, np.uint8)
            pieces.append(_Text(np.broadcast_to(text, (n, len(text))),
                                np.broadcast_to(~finite[:, None], (n, len(text)))))
    return pieces


def format_rows(columns: Sequence[TextColumn], sep: str, missing: bytes = b"") -> Iterator[bytes]:
    """Delimited text rows, ``\\n``-terminated, a few megabytes at a time.

    The same text as ``'%d'`` / ``'%.{decimals}f'`` formatting (except that -0 is
    written 0), vectorised over rows.

    Parameters
    ----------
    columns : sequence of TextColumn (or of ``(values, decimals)`` pairs)
        The columns, each of the same length n; booleans are written
        ``True``/``False``.
    sep : str
        The one-character cell separator.
    missing : bytes, default b""
        What a float that is not finite is written as (default: an empty cell).

    Yields
    ------
    bytes
        Whole rows, ASCII.
    """
    n = len(columns[0][0]) if columns else 0
    step = max(1, _TEXT_BYTES // (24 * max(1, len(columns))))
    for start in range(0, n, step):
        stop = min(n, start + step)
        pieces: list[_Text] = []
        always = np.ones((stop - start, 1), bool)
        for i, (values, decimals) in enumerate(columns):
            pieces += _text_column(np.asarray(values[start:stop]), decimals, missing)
            end = ord(sep) if i < len(columns) - 1 else ord("\n")
            pieces.append(_Text(np.full((stop - start, 1), end, np.uint8), always))
        chars = np.concatenate([p.chars for p in pieces], axis=1)
        keep = np.concatenate([p.keep for p in pieces], axis=1)
        yield chars[keep].tobytes()
