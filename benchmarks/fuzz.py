"""Fuzz `protocol.decode` and the decoder's rebuild with mutated real packets (issue 15, sec. 5).

    python benchmarks/fuzz.py [--n 1000000] [--budget-s 0] [--capture data/captures/default-a]
                              [--seed 0] [--out DIR]

The seeds are real packets of `--capture` (its model, frames at residual levels 0-100% and four
map codecs, capture frames, control and stats) and the golden files; each input is a seed with 1-4
mutations (tests/fuzzing.py). Runs `--n` inputs, or until `--budget-s` seconds pass. Prints one JSON
object: the count, outcomes by kind, exceptions other than ProtocolError or a counted rejection
(each input saved in `--out`), the slowest inputs (max, p99.9 ms; those over 50 ms saved), and the
RSS after the first 2,000 inputs and at the end. Never run by CI (tests/test_fuzz.py runs 30 s).
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from tests.fuzzing import Harness, build_corpus, mutate, rss_mb

SLOW_MS = 50.0
WARM = 2000


def fuzz(h: Harness, n: int, budget_s: float, seed: int, out: Path) -> dict[str, Any]:
    r = random.Random(seed)
    outcomes: collections.Counter[str] = collections.Counter()
    crashes: collections.Counter[str] = collections.Counter()
    crash_examples: list[dict[str, str]] = []
    slow: list[tuple[float, str]] = []
    times = np.zeros(min(n, 5_000_000), np.float32)
    seeds = h.corpus.seeds
    rss0 = rss_peak = rss_mb()
    t_start = last = time.monotonic()
    i = 0
    while i < n and not (budget_s and time.monotonic() - t_start >= budget_s):
        desc, data = mutate(seeds, r)
        t0 = time.perf_counter()
        try:
            outcomes[h.run(data)] += 1
        except Exception as e:  # a crash: any exception the decoder service would not count
            key = f"{type(e).__name__}: {str(e)[:120]}"
            crashes[type(e).__name__] += 1
            if len(crash_examples) < 20:
                path = out / f"crash-{len(crash_examples):02d}.bin"
                path.write_bytes(data)
                crash_examples.append({"input": desc, "error": key, "file": str(path),
                                       "where": traceback.format_exc().strip().splitlines()[-3]})  # fmt: skip
        ms = 1e3 * (time.perf_counter() - t0)
        if i < len(times):
            times[i] = ms
        if ms > SLOW_MS:
            if len(slow) < 20:
                (out / f"slow-{len(slow):02d}.bin").write_bytes(data)
            slow.append((round(ms, 1), desc))
        i += 1
        if i == WARM:
            rss0 = rss_mb()
        if i % 1000 == 0:
            rss_peak = max(rss_peak, rss_mb())
            now = time.monotonic()
            if now - last >= 30:
                last = now
                note = f"rss {rss_mb():.0f} MB, crashes {sum(crashes.values())}, slow {len(slow)}"
                print(f"fuzz: {i} inputs, {now - t_start:.0f} s, {note}", file=sys.stderr, flush=True)
    ran = time.monotonic() - t_start
    t = times[: min(i, len(times))]
    rss1 = rss_mb()
    return {
        "count": i,
        "ran_s": round(ran, 1),
        "inputs_per_s": round(i / ran, 1) if ran else None,
        "outcomes": dict(outcomes.most_common()),
        "exceptions_by_type": dict(crashes),
        "crash_examples": crash_examples,
        "max_input_ms": round(float(t.max()), 2) if len(t) else None,
        "p999_input_ms": round(float(np.percentile(t, 99.9)), 2) if len(t) else None,
        "median_input_ms": round(float(np.median(t)), 3) if len(t) else None,
        "inputs_over_50ms": len(slow),
        "over_50ms_by_seed": dict(collections.Counter(d.split(":")[0] for _, d in slow).most_common()),
        "slowest": sorted(slow, reverse=True)[:10],
        "rss_mb_after_warmup": round(rss0, 1),
        "rss_mb_end": round(rss1, 1),
        "rss_mb_peak_sampled": round(max(rss_peak, rss1), 1),
        "memory_growth_mb": round(rss1 - rss0, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--budget-s", type=float, default=0.0, help="stop after this many seconds (0: none)")
    ap.add_argument("--capture", type=Path, default=Path("data/captures/default-a"))
    ap.add_argument("--frames", type=int, default=3, help="capture frames encoded as seeds (3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="crash and slow inputs (a temp dir)")
    a = ap.parse_args()
    if not (a.capture / "capture.json").is_file():
        print(f"fuzz: no capture at {a.capture} (run `skelcomp captures`)", file=sys.stderr)
        return 2
    # As the test suite does: a numpy warning (overflow, invalid value) is a crash too, since a
    # service would print it on stderr for a hostile packet.
    warnings.simplefilter("error")
    out = a.out or Path(tempfile.mkdtemp(prefix="skelcomp-fuzz-"))
    out.mkdir(parents=True, exist_ok=True)
    from skelcomp_core import jit

    jit.warm_up()
    t0 = time.monotonic()
    corpus = build_corpus(a.capture, a.frames)
    h = Harness(corpus)
    setup_s = time.monotonic() - t0
    for _, data in corpus.seeds:  # every seed as it is, first: all must decode or be rejected cleanly
        h.run(data)
    res = fuzz(h, a.n, a.budget_s, a.seed, out)
    sizes = {name: len(data) for name, data in corpus.seeds}
    report = {"benchmark": "fuzz", "capture": str(a.capture), "seed": a.seed, "out": str(out),
              "setup_s": round(setup_s, 1), "seeds": len(sizes), "seed_bytes": sizes, **res}  # fmt: skip
    report["targets_met"] = {
        "no_other_exception": not res["exceptions_by_type"],
        "memory_growth<=50MB": res["memory_growth_mb"] <= 50.0,
        "no_input>50ms": res["inputs_over_50ms"] == 0,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
