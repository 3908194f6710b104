"""numba, the one compiler of skelcomp's hot loops, and the warm-up that keeps compiling off live paths.

Kernels are plain functions over arrays, decorated with `kernel` (``numba.njit(cache=True)``), in the
module of the stage they speed up, beside the numpy function that stays their test's reference.

Compiled code is cached on disk, so only a machine's first run compiles (`scripts/setup.sh` and the
Docker build run ``skelcomp kernels`` to do it once). numba checks a cached kernel against its own
source file only, not against the kernels it calls in other files, so an edited `voxelgrid.knn_into`
would stay stale inside `levelicp`'s cached loop. The cache therefore lives in a directory named
after a hash of every kernel module's source (and the numba and Python versions): any change
starts a fresh one. It is ``$SKELCOMP_CACHE/kernels/<hash>`` (``~/.cache/skelcomp`` by default);
this and the hash, which reads the kernel modules' own sources, are the core's only file access
besides `capture`.

A service calls `warm_up()` before it declares itself live: it loads (or compiles) every kernel with
a tiny input, so no frame ever waits for LLVM. A missing numba, or a kernel that fails to compile,
is one `KernelError` whose message names the cause in one line.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])


class KernelError(RuntimeError):
    """numba is missing, or a compiled kernel could not be built or loaded."""


# The modules with kernels; each has a `warm_up()` that calls all of its kernels once on tiny inputs.
KERNEL_MODULES = (
    "skelcomp_core.camera",
    "skelcomp_core.track.voxelgrid",
    "skelcomp_core.track.denoise",
    "skelcomp_core.track.nckdtree",
    "skelcomp_core.track.segment",
    "skelcomp_core.track.levelicp",
    "skelcomp_core.track.levelpose",
    "skelcomp_core.codec.residuals",
    "skelcomp_core.codec.codec",
    "skelcomp_core.codec.temporal",
)


#: KERNEL_MODULES in groups that share no kernel (levelicp compiles voxelgrid's and nckdtree's into
#: its own; codec calls only its own and residuals'; temporal, its own), so separate processes may
#: compile one group each without writing the same cache files (`skelcomp kernels --jobs`).
KERNEL_GROUPS = (
    (
        "skelcomp_core.track.voxelgrid",
        "skelcomp_core.track.denoise",
        "skelcomp_core.track.nckdtree",
        "skelcomp_core.track.levelicp",
    ),
    (
        "skelcomp_core.camera",
        "skelcomp_core.track.segment",
        "skelcomp_core.track.levelpose",
        "skelcomp_core.codec.residuals",
        "skelcomp_core.codec.codec",
        "skelcomp_core.codec.temporal",
    ),
)


def cache_dir() -> Path:
    """Where the compiled kernels of these exact sources are cached."""
    h = hashlib.sha256(f"{sys.version}|{_numba_version()}".encode())
    root = Path(__file__).resolve().parent.parent  # the directory holding skelcomp_core/
    for name in sorted({*KERNEL_MODULES, __name__}):
        h.update((root / (name.replace(".", "/") + ".py")).read_bytes())
    base = os.environ.get("SKELCOMP_CACHE") or str(Path.home() / ".cache" / "skelcomp")
    return Path(base) / "kernels" / h.hexdigest()[:16]


def _numba_version() -> str:
    try:
        from importlib.metadata import version

        return version("numba")
    except Exception:
        return "none"


os.environ["NUMBA_CACHE_DIR"] = str(cache_dir())
_numba: Any = None
_IMPORT_ERROR: str | None = None
try:
    import numba as _numba
except ImportError as _e:  # exercised by a test that hides numba
    _IMPORT_ERROR = f"numba is not installed ({_e}); install it with `pip install numba`"
else:
    _numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]  # numba may have been imported before us


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


_KERNELS: list[Any] = []  # every dispatcher `kernel` made, for `specializations`


def kernel(fn: F) -> F:
    """``numba.njit(cache=True, nogil=True)``: compiled on first call (or loaded from the cache)."""
    if _numba is None:

        def missing(*args: Any, **kwargs: Any) -> Any:
            raise KernelError(_IMPORT_ERROR)

        return cast(F, missing)
    dispatcher = _numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    _KERNELS.append(dispatcher)
    return cast(F, dispatcher)


def readonly(a: Any) -> Any:
    """A read-only view of array `a` (no copy). numba compiles a kernel separately for read-only and
    writable arrays; kernel wrappers pass arguments that may come either way (an image decoded from
    a packet, or made in memory) through this, so one specialization, the warmed one, serves both."""
    v = a.view()
    v.flags.writeable = False
    return v


def specializations() -> dict[str, int]:
    """How many type specializations each kernel has loaded or compiled so far in this process.

    A service takes this after `warm_up()`; a kernel whose count grows later was compiled on the
    live path (called with argument types the warm-up did not cover, e.g. a read-only array)."""
    return {f"{d.py_func.__module__}.{d.__name__}": len(d.signatures) for d in _KERNELS}


def new_specializations(before: dict[str, int]) -> list[str]:
    """The kernels with more specializations than in `before` (see `specializations`)."""
    now = specializations()
    return sorted(k for k, n in now.items() if n > before.get(k, 0))


def require() -> None:
    """Raise KernelError if numba cannot be imported."""
    if _IMPORT_ERROR is not None:
        raise KernelError(_IMPORT_ERROR)


def warm_up(modules: tuple[str, ...] | None = None) -> None:
    """Load (or, on a machine's first run, compile) every kernel (of `modules`; default all).

    Raises KernelError with the kernel module and the cause in one line.
    """
    require()
    for name in KERNEL_MODULES if modules is None else modules:
        try:
            importlib.import_module(name).warm_up()
        except KernelError:
            raise
        except Exception as e:  # numba's errors come from deep inside its pipeline: one line of them
            raise KernelError(f"the compiled kernels of {name} failed to build: {_first_line(e)}") from None
