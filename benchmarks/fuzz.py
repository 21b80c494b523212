"""Fuzzing, the long run: mutate small valid inputs and run the readers and the commands on them.

The corpus, the mutations and the case runner are ``tests/fuzzing.py`` (shared with
``tests/test_fuzz.py``, which runs a short version of the same cases).

Usage::

    python benchmarks/fuzz.py [--cases 5000] [--seed 0] [--cli-every 8] [--timeout 10]

prints the cases tried, the outcome counts (ok / MocapError / other exception), the
slowest case and the peak RSS, and every failing case (with the seed to replay it:
``--replay SEED``).
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from fuzzing import (Case, Result, bomb, build_corpus, make_case, memory_limit, peak_rss_mb,  # noqa: E402
                     quiet_logging, run_case, signature)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=5000, help="cases to run (default 5000)")
    parser.add_argument("--seed", type=int, default=0, help="first case's seed (default 0)")
    parser.add_argument("--cli-every", type=int, default=8,
                        help="run a mocap command on every N-th case, the library on the others (default 8)")
    parser.add_argument("--timeout", type=float, default=10.0, help="time limit per case, s (default 10)")
    parser.add_argument("--memory-mb", type=int, default=1536,
                        help="address space allowed beyond the start-up size, MB (default 1536)")
    parser.add_argument("--replay", type=int, default=None, help="run only the case of this seed, verbosely")
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    quiet_logging()
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        corpus = build_corpus(Path(tmp) / "corpus")
        for compression in ("zstd", "lz4"):
            bomb(compression)
        # warm up (imports, first figure) so that the time of a case is its own
        run_case(Case("recording", "zstd.mcap", corpus.data["zstd.mcap"], "none", ["motors", "{input}", "-o",
                                                                                    "{out}/m.png"]),
                 corpus, Path(tmp) / "warm", timeout=0)
        seeds = [args.replay] if args.replay is not None else range(args.seed, args.seed + args.cases)
        counts = {"ok": 0, "MocapError": 0, "other": 0}
        failures: list[tuple[int, Case, Result]] = []
        slowest: tuple[float, int, str] = (0.0, -1, "")
        with memory_limit(args.memory_mb << 20) as limit:
            for n, seed in enumerate(seeds, 1):
                rnd = random.Random(seed)
                case = make_case(corpus, rnd, cli=(seed % args.cli_every == 0) or args.replay is not None)
                result = run_case(case, corpus, Path(tmp) / "case", timeout=args.timeout)
                counts[result.outcome] += 1
                if result.seconds > slowest[0]:
                    slowest = (result.seconds, seed, f"{case.kind} {case.base}: {case.what}"
                               + (f" | mocap {case.command[0]}" if case.command else ""))
                if result.outcome == "other":
                    failures.append((seed, case, result))
                if args.replay is not None:
                    print(f"case {seed}: {case.kind} {case.base}: {case.what}; command {case.command}")
                    print(f"{result.outcome} in {result.seconds:.3f} s: {result.detail}")
                if n % 500 == 0:
                    print(f"  {n} cases, {counts}, {time.perf_counter() - started:.0f} s", flush=True)
        total = time.perf_counter() - started
    print(f"cases tried: {sum(counts.values())} ({args.cli_every and sum(1 for s in seeds if s % args.cli_every == 0)}"
          f" through a mocap command), seeds {args.seed}..{args.seed + args.cases - 1}")
    print(f"outcomes: ok {counts['ok']}, MocapError {counts['MocapError']}, other exception {counts['other']}")
    print(f"slowest case: {slowest[0]:.3f} s (seed {slowest[1]}: {slowest[2]})")
    print(f"peak RSS: {peak_rss_mb():.0f} MB; address-space limit: "
          f"{'none' if limit is None else f'{limit / 2**20:.0f} MB'}; total {total:.0f} s")
    kinds: dict[str, list[int]] = {}
    for seed, case, result in failures:
        kinds.setdefault(signature(result.detail), []).append(seed)
    if kinds:
        print(f"distinct failures: {len(kinds)}")
        for sig, which in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
            print(f"  {len(which):4d} x {sig}  (seeds {', '.join(map(str, which[:5]))}{', ...' if len(which) > 5 else ''})")
    for seed, case, result in failures[:20]:
        print(f"\nFAILED seed {seed}: {case.kind} {case.base}: {case.what}"
              f"{' | mocap ' + ' '.join(case.command) if case.command else ''}\n{result.detail.rstrip()}")
    if len(failures) > 20:
        print(f"\n... and {len(failures) - 20} more failures")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
