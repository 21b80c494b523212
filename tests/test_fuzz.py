"""Fuzzing the readers and the commands (issue 7), the short run for CI.

Hypothesis drives the mutations of ``tests/fuzzing.py`` (bit flips, byte
overwrites, truncations, splices, MCAP record lengths, chunk sizes, CRCs, string
lengths and CDR fields set to extremes, inside chunks with a correct CRC too,
decompression bombs, mutated rig JSON and CSV) over tiny valid inputs. A case
passes when nothing but a MocapError escapes the library, and a command exits 0,
or 1 with one ``error: ...`` line, no traceback, nothing written and its input
unchanged. Every case runs under a generous time limit (a hang guard, ten times
the slowest case's usual time, not a speed requirement), and the whole module
under an address-space limit, so hangs and memory bombs fail too. The long run
is ``python benchmarks/fuzz.py --cases 5000``.
"""

from __future__ import annotations

import resource

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzzing as fuzz


#: A case running longer hangs (SIGALRM): ten times the slowest command's usual time,
#: so that a busy machine never fails a case. Hypothesis has no deadline of its own.
CASE_LIMIT_S = 100.0
#: Address space allowed beyond what the module starts with.
MEMORY_BYTES = 1 << 30


def _settings(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def _quiet_logging():
    fuzz.quiet_logging()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz-case")


@pytest.fixture(scope="module", autouse=True)
def bounded_memory():
    """The module under an address-space limit; its peak RSS checked at the end."""
    for compression in ("zstd", "lz4"):
        fuzz.bomb(compression)                  # built before the limit
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with fuzz.memory_limit(MEMORY_BYTES):
        yield
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak) / 1024
    assert grown_mb < 400, f"the peak RSS grew by {grown_mb:.0f} MB while fuzzing"


def check(case, corpus, workdir) -> None:
    result = fuzz.run_case(case, corpus, workdir, timeout=CASE_LIMIT_S)
    assert result.outcome != "other", (
        f"{case.kind} {case.base}: {case.what}"
        f"{' | mocap ' + ' '.join(case.command) if case.command else ''}\n{result.detail}")


@pytest.mark.slow
@_settings(600)
@given(rnd=st.randoms())
def test_recording_readers(corpus, workdir, rnd):
    check(fuzz.make_case(corpus, rnd, kind="recording"), corpus, workdir)


@_settings(200)
@given(kind=st.sampled_from(["rig", "points", "markers"]), rnd=st.randoms())
def test_rig_points_and_markers_readers(corpus, workdir, kind, rnd):
    check(fuzz.make_case(corpus, rnd, kind=kind), corpus, workdir)


@_settings(300)
@given(kind=st.sampled_from(["recording", "recording", "rig", "points", "markers"]), rnd=st.randoms())
def test_commands(corpus, workdir, kind, rnd):
    case = fuzz.make_case(corpus, rnd, kind=kind, cli=True, commands=("info", "reconstruct", "coverage",
                                                                       "calibrate"))
    check(case, corpus, workdir)


@_settings(6)
@given(rnd=st.randoms())
def test_commands_that_draw(corpus, workdir, rnd):
    case = fuzz.make_case(corpus, rnd, kind="recording", cli=True, commands=("motors", "figures"))
    check(case, corpus, workdir)


def test_the_harness_catches_what_it_should(corpus, workdir, monkeypatch):
    """A reader bug (an exception other than MocapError), a hang and a memory bomb each fail a case."""
    import time

    from mocaptools import recording

    case = fuzz.Case("recording", "zstd.mcap", corpus.data["zstd.mcap"], "none")
    assert fuzz.run_case(case, corpus, workdir).outcome == "ok"

    def broken(*args, **kwargs):
        raise IndexError("a bug")

    monkeypatch.setattr(recording, "_decode_image", broken)
    assert fuzz.run_case(case, corpus, workdir).outcome == "other"

    def hang(*args, **kwargs):
        time.sleep(30)

    monkeypatch.setattr(recording, "_decode_image", hang)
    result = fuzz.run_case(case, corpus, workdir, timeout=0.5)
    assert result.outcome == "other" and "timeout" in result.detail

    def bomb(*args, **kwargs):
        return bytearray(2 * MEMORY_BYTES)

    monkeypatch.setattr(recording, "_decode_image", bomb)
    result = fuzz.run_case(case, corpus, workdir)
    assert result.outcome == "other" and "MemoryError" in result.detail
    monkeypatch.undo()
    cli = fuzz.Case("recording", "zstd.mcap", b"not a recording", "garbage", ["info", "{input}"])
    result = fuzz.run_case(cli, corpus, workdir)
    assert result.outcome == "MocapError" and result.detail.startswith("error: ")
