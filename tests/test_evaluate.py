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


@pytest.mark.slow  # about 10 s
def test_curves_run_every_setting_in_one_pass_and_plot_each_metric(tmp_path: Path, capture_30) -> None:  # type: ignore[no-untyped-def]
    from services.tools.evaluate import CURVE_METHODS, verdicts

    _, cap = capture_30
    out = tmp_path / "curves"
    r = _cli(str(cap.path), "--frames", "1", "--stride", "4", "--json", "--curves", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert [m["name"] for m in s["methods"]] == list(CURVE_METHODS)
    m = {e["name"]: e for e in s["methods"]}
    # Each peer's curve runs from its cheapest setting to its best.
    assert m["draco@8"]["bytes_total"] < m["draco@12"]["bytes_total"]
    assert m["draco@8"]["d1_psnr_db"] < m["draco@12"]["d1_psnr_db"]
    assert m["h264@51"]["bytes_total"] < m["h264@18"]["bytes_total"]
    assert m["h264@18"]["d1_psnr_db"] is None  # lossless depth
    lossy = m["h264-lossy-depth@18"]
    assert lossy["d1_psnr_db"] is not None and lossy["bytes_total"] < m["h264@18"]["bytes_total"]
    plots = s["curves"]["plots"]
    assert sorted(Path(p).name for p in plots) == ["rd_d1.png", "rd_render.png", "rd_y.png"]
    assert all(Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in plots)
    for key in ("verdicts", "verdicts_d1", "verdicts_y"):
        assert set(s["curves"][key]) == {"draco", "h264", "h264-lossy-depth"}
    # The verdict rule on a made-up summary: a peer point is dominated when skelcomp at equal or
    # fewer bits per point scores at least as well.
    fake = {
        "methods": [
            {"name": "skelcomp-0", "bits_per_point": 1.0, "render_psnr_db": 30.0},
            {"name": "skelcomp-100", "bits_per_point": 5.0, "render_psnr_db": 36.0},
            {"name": "draco@8", "bits_per_point": 5.0, "render_psnr_db": 35.0},
            {"name": "draco@9", "bits_per_point": 4.0, "render_psnr_db": 31.0},
            {"name": "draco@10", "bits_per_point": 0.5, "render_psnr_db": 20.0},
        ]
    }
    v = verdicts(fake)["draco"]
    assert v.startswith("skelcomp dominates at 1 of 3 points; not at draco@9") and "draco@10" in v
    # An inter-frame point is skelcomp's too, and plots as its own curve.
    fake["methods"].append({"name": "skelcomp-inter-50", "bits_per_point": 3.9, "render_psnr_db": 31.0})
    v = verdicts(fake)["draco"]
    assert v.startswith("skelcomp dominates at 2 of 3 points; not at draco@10"), v
    assert set(verdicts(fake)) == {"draco"}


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
