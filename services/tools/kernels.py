"""`skelcomp kernels`: compile the numba kernels into their on-disk cache, or check that they load."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from services.args import Subcommands, positive_int
from skelcomp_core import jit


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "kernels",
        help="compile the numba kernels once (setup does it), or check they load",
        description=(
            "Compile skelcomp's numba kernels into the on-disk cache (about half a minute on two cores, "
            "once per machine and version of the kernels; scripts/setup.sh and the Docker build run it), "
            "or load them "
            "from there (a second or two). Prints where the cache is and how long it took."
        ),
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=None,
        help="compile in this many processes, one group of kernels each (default: one per core, at most "
        f"{len(jit.KERNEL_GROUPS)})",
    )
    p.set_defaults(func=_cmd)


def default_jobs() -> int:
    return min(len(jit.KERNEL_GROUPS), os.cpu_count() or 1)


def compile_kernels(jobs: int | None = None, on_compile: Callable[[Path], None] | None = None) -> bool:
    """Load every kernel here, compiling them first if the cache has none of this version's:
    then `on_compile(cache dir)` is told, and the groups (`jit.KERNEL_GROUPS`) compile side by side
    in `jobs` processes. True if any kernel was compiled. A KernelError says why in one line."""
    cache = jit.cache_dir()
    before = set(cache.rglob("*.nbi")) if cache.exists() else set()
    jobs = default_jobs() if jobs is None else jobs
    if not before and on_compile is not None:
        on_compile(cache)
    if not before and jobs > 1:
        jit.require()
        groups = jit.KERNEL_GROUPS
        with ProcessPoolExecutor(min(jobs, len(groups)), multiprocessing.get_context("spawn")) as pool:
            for f in [pool.submit(jit.warm_up, g) for g in groups]:
                f.result()  # a KernelError comes back here, with its one line
    jit.warm_up()
    return bool(set(cache.rglob("*.nbi")) - before)  # numba writes an index for each kernel it compiles


def _cmd(a: argparse.Namespace) -> int:
    cache = jit.cache_dir()
    t0 = time.perf_counter()
    fresh = compile_kernels(a.jobs)
    s = {"cache": str(cache), "compiled": fresh, "seconds": round(time.perf_counter() - t0, 2)}
    if a.json:
        print(json.dumps(s))
    else:
        print(f"kernels {'compiled' if fresh else 'loaded'} in {s['seconds']} s ({cache})")
    return 0
