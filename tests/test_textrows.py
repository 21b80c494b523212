"""Text rows of numbers: the same text as printf, missing values as asked."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.textrows import TextColumn, format_rows


@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(st.one_of(st.floats(-1e6, 1e6), st.sampled_from([np.nan, np.inf, -np.inf])),
                    min_size=1, max_size=40),
    integers=st.lists(st.integers(-2**62, 2**62), min_size=1, max_size=40),
    decimals=st.integers(0, 6),
)
def test_text_formatting_matches_printf(values, integers, decimals):
    values = np.array(values)
    n = min(len(values), len(integers))
    values, integers = values[:n], np.array(integers[:n], dtype=np.int64)
    flags = values > 0
    columns = [TextColumn(integers, None), TextColumn(values, decimals), TextColumn(flags, None)]
    text = b"".join(format_rows(columns, ",")).decode()
    lines = text.split("\n")
    assert lines[-1] == "" and len(lines) == n + 1
    for line, i, v, flag in zip(lines, integers.tolist(), values.tolist(), flags.tolist()):
        a, b, c = line.split(",")
        assert a == str(i) and c == str(flag)
        if not np.isfinite(v):
            assert b == ""
        else:  # printf's text, but for the sign of zero and ties in the last digit
            printf = "%.*f" % (decimals, v)
            if float(printf) == 0:
                printf = printf.lstrip("-")
            assert b == printf or abs(float(b) - float(printf)) <= 1.000001 * 10.0**-decimals
            assert len(b.partition(".")[2]) == decimals


def test_text_formatting_writes_missing_values_as_asked():
    columns = [(np.array([1, 2, 3, 4]), None), (np.array([1.5, np.nan, np.inf, -0.25]), 2)]
    assert b"".join(format_rows(columns, "\t", missing=b"NaN")) == b"1\t1.50\n2\tNaN\n3\tNaN\n4\t-0.25\n"
    assert b"".join(format_rows(columns, ",")) == b"1,1.50\n2,\n3,\n4,-0.25\n"


def test_rows_come_in_pieces_of_a_few_megabytes_and_join_up(monkeypatch):
    import mocaptools.textrows as textrows

    monkeypatch.setattr(textrows, "_TEXT_BYTES", 24 * 2 * 5)          # 5 rows of 2 columns at a time
    columns = [TextColumn(np.arange(12), None), TextColumn(np.linspace(-1, 1, 12), 3)]
    pieces = list(format_rows(columns, ";"))
    assert len(pieces) == 3 and all(p.endswith(b"\n") for p in pieces)
    assert b"".join(pieces).decode() == "".join(f"{i};{v:.3f}\n" for i, v in zip(range(12), np.linspace(-1, 1, 12)))
    assert list(format_rows([], ",")) == []
