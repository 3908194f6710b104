"""`skelcomp kernels`: compile the numba kernels into their on-disk cache, or check that they load."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor

from services.args import Subcommands, positive_int
from skelcomp_core import jit


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "kernels",
        help="compile the numba kernels once (setup does it), or check they load",
        description=(
            "Compile skelcomp's numba kernels into the on-disk cache (about a minute, once per machine "
            "and version of the kernels; scripts/setup.sh and the Docker build run it), or load them "
            "from there (a second or two). Prints where the cache is and how long it took."
        ),
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=min(len(jit.KERNEL_GROUPS), os.cpu_count() or 1),
        help="compile in this many processes, one group of kernels each (default: one per core, at most "
        f"{len(jit.KERNEL_GROUPS)})",
    )
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    cache = jit.cache_dir()
    before = set(cache.rglob("*.nbi")) if cache.exists() else set()
    t0 = time.perf_counter()
    if not before and a.jobs > 1:
        # A cold cache: the groups compile side by side, then this process loads them all.
        jit.require()
        groups = jit.KERNEL_GROUPS
        with ProcessPoolExecutor(min(a.jobs, len(groups)), multiprocessing.get_context("spawn")) as pool:
            for f in [pool.submit(jit.warm_up, g) for g in groups]:
                f.result()  # a KernelError comes back here, with its one line
    jit.warm_up()
    fresh = bool(set(cache.rglob("*.nbi")) - before)  # numba wrote an index for each kernel it compiled
    s = {"cache": str(cache), "compiled": fresh, "seconds": round(time.perf_counter() - t0, 2)}
    if a.json:
        print(json.dumps(s))
    else:
        print(f"kernels {'compiled' if fresh else 'loaded'} in {s['seconds']} s ({cache})")
    return 0
