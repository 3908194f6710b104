"""The compiled kernels: a missing numba or a kernel that fails to build is one clear line."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from skelcomp_core import jit


def test_a_missing_numba_is_one_line_naming_it() -> None:
    code = (
        "import sys; sys.modules['numba'] = None\nfrom services.cli import main\nsys.exit(main(['kernels']))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "numba is not installed" in lines[0], p.stderr


def test_a_kernel_that_fails_to_compile_is_one_line_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "broken_kernels.py").write_text(
        textwrap.dedent(
            """
            from skelcomp_core.jit import kernel

            @kernel
            def bad(x):
                return x + "a string"

            def warm_up():
                bad(1.0)
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(jit, "KERNEL_MODULES", ("broken_kernels",))
    with pytest.raises(jit.KernelError) as e:
        jit.warm_up()
    msg = str(e.value)
    assert "\n" not in msg and "broken_kernels" in msg and "TypingError" in msg


def test_the_cache_is_named_after_the_kernel_sources(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """An edited kernel module gets a fresh cache: numba alone would keep a stale copy of a kernel
    compiled into another module's."""
    monkeypatch.setenv("SKELCOMP_CACHE", str(tmp_path))
    a = jit.cache_dir()
    assert a.parent == tmp_path / "kernels"
    monkeypatch.setattr(jit, "KERNEL_MODULES", (*jit.KERNEL_MODULES[:-1],))
    assert jit.cache_dir() != a
