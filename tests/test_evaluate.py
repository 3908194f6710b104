"""`skelcomp evaluate`: every method on the same frames, the JSON schema, the plot, bad flags."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

NAMES = ["skelcomp-0", "skelcomp-25", "skelcomp-50", "skelcomp-100", "yang", "rvl-jpeg", "h264", "draco"]
FIELDS = [
    "ratio",
    "bits_per_point",
    "mbit_s",
    "encode_ms",
    "decode_ms",
    "render_psnr_db",
    "d1_psnr_db",
    "y_psnr_db",
]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "evaluate", *args], capture_output=True, text=True, check=False
    )


@pytest.mark.slow  # about 10 s
def test_evaluate_json_schema_numbers_and_plot(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    plot = tmp_path / "rd.png"
    r = _cli(str(cap.path), "--frames", "2", "--json", "--plot", str(plot))
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["frames"] == 2
    assert [m["name"] for m in s["methods"]] == NAMES
    m = {e["name"]: e for e in s["methods"]}
    raw = s["raw_bytes_per_frame"] * 2
    for name, e in m.items():
        for f in FIELDS:
            assert f in e, (name, f)
        assert len(e["per_frame"]["bytes"]) == 2
        # The ratio counts everything sent, the model packet included.
        assert math.isclose(e["ratio"], raw / (e["model_bytes"] + sum(e["per_frame"]["bytes"])))
        assert math.isclose(
            e["bits_per_point"] * s["reference_points_median"], 8 * e["bytes_total"] / 2, rel_tol=0.05
        )
        assert e["encode_ms"] > 0 and e["decode_ms"] > 0
        assert e["render_psnr_db"] is not None and 15.0 < e["render_psnr_db"] < 60.0, name
        assert e["y_psnr_db"] is not None and e["y_psnr_db"] > 10.0, name
    # skelcomp: one shared model packet; more residuals, more bytes per frame; motion-only is tiny.
    sk = [m[f"skelcomp-{x}"] for x in (0, 25, 50, 100)]
    assert len({e["model_bytes"] for e in sk}) == 1 and sk[0]["model_bytes"] > 10_000
    assert sk[0]["frame_bytes_median"] < 600
    assert sk[0]["frame_bytes_median"] < sk[1]["frame_bytes_median"] < sk[3]["frame_bytes_median"]
    # Residual levels resample the frame on their grids: finer grids, more points.
    assert sk[1]["points_out_median"] < sk[2]["points_out_median"] < sk[3]["points_out_median"]
    # Lossless depth: identical geometry (D1 infinite -> null); yang and rvl differ only in depth bytes.
    for name in ("yang", "rvl-jpeg", "h264"):
        assert m[name]["d1_psnr_db"] is None
        assert m[name]["model_bytes"] == 0
    assert m["yang"]["render_psnr_db"] == m["rvl-jpeg"]["render_psnr_db"]
    assert m["yang"]["bytes_total"] != m["rvl-jpeg"]["bytes_total"]
    assert m["draco"]["d1_psnr_db"] is not None and m["draco"]["d1_psnr_db"] > 60.0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "evaluating" in r.stderr  # progress on stderr, stdout stays one JSON object


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--frames", "0"], "--frames"),
        (["--frames", "two"], "--frames"),
        (["--stride", "-1"], "--stride"),
        (["--bogus"], "unrecognized"),
        (["--methods", "skelcomp-100,mpeg2"], "--methods"),
        (["--h264-crf", "52"], "--h264-crf"),
    ],
)
def test_bad_flags_exit_2_with_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    r = _cli(str(tmp_path), *args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("skelcomp") and needle in last, r.stderr


def test_missing_capture_and_plot_directory_exit_2(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    _, cap = capture_30
    for args in ([str(tmp_path / "nope")], [str(cap.path), "--plot", str(tmp_path / "no" / "rd.png")]):
        r = _cli(*args, "--frames", "1")
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("skelcomp evaluate: error:")
