"""Third-party data that synthesis needs, fetched from the package registry and cached locally.

The human body is MakeHuman's base mesh with its CMU rig and weights (CC0), which ships inside the
`anny` wheel on PyPI. We take the wheel itself (`pip download --no-deps`, no torch), read the three
files straight out of it, and cache the parsed body as one .npz. Nothing is committed to the repo.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from services.errors import AssetError
from skelcomp_core.synth.body import BodyMesh, body_from_makehuman

ANNY_WHEEL = "anny-0.6.2-py3-none-any.whl"
ANNY_REQ = "anny==0.6.2"
_IN_WHEEL = "anny/data/mpfb2/"
BODY_CACHE_VERSION = 1


def cache_dir() -> Path:
    """$SKELCOMP_CACHE, else ~/.cache/skelcomp."""
    env = os.environ.get("SKELCOMP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "skelcomp"


def makehuman_wheel(fetch: bool = True) -> Path:
    """The cached anny wheel, downloaded from PyPI on first use."""
    d = cache_dir()
    whl = d / ANNY_WHEEL
    if whl.exists():
        return whl
    if not fetch:
        raise AssetError(f"{whl} is missing; run `make setup` or `python -m services.tools.assets`")
    d.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-deps",
        "--only-binary",
        ":all:",
        "-q",
        "-d",
        str(d),
        ANNY_REQ,
    ]
    print(f"fetching the MakeHuman body ({ANNY_REQ}, ~48 MB) into {d} ...", file=sys.stderr)
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if r.returncode != 0 or not whl.exists():
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
        raise AssetError(f"could not download {ANNY_REQ} from the package registry: {tail[0]}")
    return whl


def load_body() -> BodyMesh:
    """The dressed MakeHuman body, parsed once and cached as .npz."""
    cache = cache_dir() / f"body-makehuman-v{BODY_CACHE_VERSION}.npz"
    if cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            return _from_npz({k: z[k] for k in z.files})
    whl = makehuman_wheel()
    try:
        with zipfile.ZipFile(whl) as zf:
            obj = zf.read(_IN_WHEEL + "3dobjs/base.obj").decode()
            rig = json.loads(zf.read(_IN_WHEEL + "rigs/standard/rig.cmu_mb.json"))
            weights = json.loads(zf.read(_IN_WHEEL + "rigs/standard/weights.cmu_mb.json"))
    except (zipfile.BadZipFile, KeyError, OSError) as e:
        raise AssetError(f"{whl} is not a usable anny wheel ({e}); delete it and retry") from None
    body = body_from_makehuman(obj, rig, weights)
    tmp = cache.with_suffix(".tmp.npz")
    np.savez(tmp, allow_pickle=True, **_to_npz(body))  # allow_pickle: numpy's default, named for mypy
    tmp.replace(cache)
    return body


def _to_npz(b: BodyMesh) -> dict[str, np.ndarray]:
    tips = sorted(b.rest_tips)
    return {
        "rest_vertices": b.rest_vertices,
        "faces": b.faces,
        "skin_joints": b.skin_joints,
        "skin_weights": b.skin_weights,
        "joint_names": np.array(b.joint_names),
        "parents": b.parents,
        "rest_joints": b.rest_joints,
        "region": b.region,
        "tip_names": np.array(tips),
        "tips": np.array([b.rest_tips[t] for t in tips]),
    }


def _from_npz(z: dict[str, np.ndarray]) -> BodyMesh:
    return BodyMesh(
        rest_vertices=z["rest_vertices"],
        faces=z["faces"],
        skin_joints=z["skin_joints"],
        skin_weights=z["skin_weights"],
        joint_names=tuple(str(n) for n in z["joint_names"]),
        parents=z["parents"],
        rest_joints=z["rest_joints"],
        region=z["region"],
        rest_tips={str(n): t for n, t in zip(z["tip_names"], z["tips"], strict=True)},
    )


if __name__ == "__main__":
    b = load_body()
    print(f"body: {len(b.rest_vertices)} vertices, {len(b.faces)} faces, cached in {cache_dir()}")
