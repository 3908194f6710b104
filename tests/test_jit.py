"""The compiled kernels: a missing numba or a kernel that fails to build is one clear line."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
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


def test_a_live_frame_compiles_nothing_after_the_warm_up(capture_30) -> None:  # type: ignore[no-untyped-def]
    """What a live encoder and decoder do with a frame (packets decoded into read-only images, the
    model from its packet) runs on the kernels warm_up() loaded: no compilation on the live path."""
    from protocol import CaptureFrame, FrameFlags, decode, encode
    from services.stream import CompressConfig, StreamDecoder, StreamEncoder
    from skelcomp_core.camera import Fuser
    from skelcomp_core.capture import load_initial_skeleton

    _, cap = capture_30
    jit.warm_up()
    before = jit.specializations()

    def images(i: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        f = cap.frame(i)
        msgs = [
            decode(encode(CaptureFrame(f"c{k}", i, i, 0.0, d, c)))
            for k, (d, c) in enumerate(zip(f.depth_mm, f.color_rgb, strict=True))
        ]
        assert all(isinstance(m, CaptureFrame) and not m.depth_mm.flags.writeable for m in msgs)
        return [m.depth_mm for m in msgs], [m.color_rgb for m in msgs]  # type: ignore[union-attr]

    fuser = Fuser(cap.cameras)
    d, c = images(0)
    enc = StreamEncoder(load_initial_skeleton(cap.path), fuser.fuse(d, c, 2, normals=True),  # type: ignore[arg-type]
                        raw_bytes_per_frame=1, fps=cap.fps, cfg=CompressConfig(keyframe_every=3))  # fmt: skip
    dec = StreamDecoder()
    dec.set_model(decode(encode(enc.model)))  # type: ignore[arg-type]
    flags = []
    for i in (1, 2, 3):  # a keyframe, then delta frames
        d, c = images(i)
        cloud, dense = fuser.fuse_pair(d, c, 4, 2)  # type: ignore[arg-type]
        fp, _ = enc.pack(cloud, enc.tracker.track(cloud), i, 0.0, residual_cloud=dense)
        flags.append(bool(fp.flags & FrameFlags.DELTA))
        pts, _ = dec.decode(decode(encode(fp)))  # type: ignore[arg-type]
        assert len(pts) > 1000
    assert flags == [False, True, True]
    assert jit.new_specializations(before) == []


def test_the_compile_groups_cover_every_kernel_module_once() -> None:
    """`skelcomp kernels --jobs` compiles one group per process: every module in exactly one."""
    from skelcomp_core import jit

    flat = [m for g in jit.KERNEL_GROUPS for m in g]
    assert sorted(flat) == sorted(jit.KERNEL_MODULES) and len(flat) == len(set(flat))
