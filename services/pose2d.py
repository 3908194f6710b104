"""2-D body keypoints from colour images: MediaPipe's BlazePose, the model that ships in its wheel.

`mediapipe==0.10.14` carries `pose_landmark_full.tflite` and `pose_detection.tflite` inside the wheel,
so it runs offline (later wheels dropped the bundled models and fetch them at run time). It is
installed by scripts/setup.sh with `--no-deps`: its declared dependencies pull jax and a second,
non-headless OpenCV that the pose solution never imports. Without it, `available()` is False and
the initialization falls back to geometry alone.
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from typing import Any

import numpy as np
import numpy.typing as npt

from skelcomp_core.camera import Camera, FusedCloud
from skelcomp_core.track.init import InitResult, initialize
from skelcomp_core.track.keypoints import (
    N_LANDMARKS,
    Landmarks,
    Silhouettes,
    initialize_from_landmarks,
    projection_matrices,
    triangulate,
)

F64 = npt.NDArray[np.float64]
METHODS = ("auto", "keypoints", "geometry")
METHOD_HELP = (
    "how the skeleton is estimated: keypoints (BlazePose 2-D keypoints in every cluster's colour "
    "image, triangulated), geometry (a template fitted to the cloud) or auto (keypoints where the "
    "pose model is installed, else geometry)"
)


@contextmanager
def _stderr_muted() -> Iterator[None]:
    """File descriptor 2 to /dev/null: building the graph, MediaPipe's C++ side prints a few INFO and
    warning lines (the XNNPACK delegate, feedback tensors) that say nothing to a user."""
    if threading.current_thread() is not threading.main_thread():
        yield  # descriptor 2 is the whole process's: another thread's lines would go too
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


# MediaPipe's protobuf use warns on every call (GetPrototype is deprecated): not ours to fix.
_PROTOBUF_WARNING = r"SymbolDatabase\.GetPrototype\(\) is deprecated"
warnings.filterwarnings("ignore", message=_PROTOBUF_WARNING, category=UserWarning)


@contextmanager
def _quiet() -> Iterator[None]:
    """That warning off where the filters above were replaced (pytest's "error"). Only in the main
    thread: catch_warnings swaps the process's filters, and another thread would see the swap."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_PROTOBUF_WARNING, category=UserWarning)
        yield


def available() -> bool:
    """Whether the pose model is installed."""
    try:
        with _quiet():
            import mediapipe.python.solutions.pose  # noqa: F401
    except ImportError:
        return False
    return True


class PoseDetector:
    """BlazePose (full) on single images. `detect` returns (33, 2) pixel coordinates and (33,)
    visibilities in [0, 1], all zero when no person is found."""

    def __init__(self, min_detection_confidence: float = 0.3) -> None:
        with _quiet(), _stderr_muted():
            import mediapipe.python.solutions.pose as mp_pose

            self._pose: Any = mp_pose.Pose(
                static_image_mode=True, model_complexity=1, min_detection_confidence=min_detection_confidence
            )
        self._warm = False

    def detect(self, rgb: npt.NDArray[np.uint8]) -> tuple[F64, F64]:
        h, w = rgb.shape[:2]
        # The first call builds the graph, and that is when MediaPipe's C++ side prints.
        with _quiet(), _stderr_muted() if not self._warm else nullcontext():
            res = self._pose.process(np.ascontiguousarray(rgb))
        self._warm = True
        uv = np.zeros((N_LANDMARKS, 2))
        vis = np.zeros(N_LANDMARKS)
        if res.pose_landmarks is not None:
            for k, lm in enumerate(res.pose_landmarks.landmark):
                uv[k] = (lm.x * w, lm.y * h)
                vis[k] = lm.visibility
        return uv, vis

    def close(self) -> None:
        self._pose.close()


_detectors: list[PoseDetector] = []


def warm_up(workers: int = 1) -> None:
    """Load the model `workers` times (one per thread that runs it) and run each once (the first run
    is when MediaPipe's C++ side prints, quieted in the main thread only). Does nothing without the
    model, or when that many are loaded already."""
    if len(_detectors) >= workers or not available():
        return
    # MediaPipe starts its graph's threads here: they inherit this thread's signal mask, so with
    # SIGTERM and SIGINT blocked they never take the process's signals, and one that comes
    # meanwhile waits for the unblock below.
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    try:
        while len(_detectors) < workers:
            if not _detectors:
                atexit.register(close)  # the graphs' threads stopped before the interpreter's teardown
            _detectors.append(PoseDetector())
            _detectors[-1].detect(np.zeros((64, 64, 3), np.uint8))
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def close() -> None:
    """Close the models loaded (their graphs' threads stop here, not at exit)."""
    while _detectors:
        _detectors.pop().close()


def detect_views(images: list[npt.NDArray[np.uint8] | None], workers: int = 1) -> tuple[F64, F64]:
    """Every view's keypoints: (V, 33, 2) and (V, 33); a missing image (None) sees nothing. With
    workers > 1, that many models share the views, each in its own thread (MediaPipe runs a graph on
    one core: two take a frame's ten views from 0.32 to 0.17 s on this project's 2-core machine)."""
    warm_up(workers)
    detectors = _detectors[:workers]
    uv = np.zeros((len(images), N_LANDMARKS, 2))
    vis = np.zeros((len(images), N_LANDMARKS))

    def run(j: int) -> None:
        for i in range(j, len(images), len(detectors)):
            im = images[i]
            if im is not None:
                uv[i], vis[i] = detectors[j].detect(im)

    if len(detectors) == 1:
        run(0)
    else:
        # _quiet in this thread: the workers see its filters (they are the process's).
        with _quiet(), ThreadPoolExecutor(len(detectors)) as pool:
            list(pool.map(run, range(len(detectors))))
    return uv, vis


def landmarks(
    cameras: list[Camera],
    images: list[npt.NDArray[np.uint8] | None],
    depths: list[npt.NDArray[np.uint16] | None] | None = None,
    workers: int = 1,
) -> Landmarks:
    """Every cluster's keypoints (`detect_views`), triangulated; with the depth images, inside the
    person's silhouettes."""
    uv, vis = detect_views(images, workers)
    sil = Silhouettes.of(depths) if depths is not None else None
    return triangulate(projection_matrices(cameras), uv, vis, silhouettes=sil)


def estimate(
    cameras: list[Camera],
    images: list[npt.NDArray[np.uint8] | None],
    depths: list[npt.NDArray[np.uint16] | None],
    cloud: FusedCloud,
    method: str = "auto",
    workers: int = 1,
) -> InitResult:
    """The frame's skeleton by `method` (METHODS), from its colour and depth images and their fused
    cloud; the keypoints by `workers` models in as many threads (`detect_views`). keypoints without
    the pose model installed is a RuntimeError naming the fix; InitError (from the core) when the
    frame shows no person."""
    if method not in METHODS:
        raise ValueError(f"unknown init method {method!r}: use {', '.join(METHODS)}")
    if method == "geometry" or (method == "auto" and not available()):
        return initialize(cloud)
    if not available():
        raise RuntimeError(
            "the keypoints method needs the pose model: run scripts/setup.sh (it installs mediapipe)"
        )
    return initialize_from_landmarks(cloud, landmarks(cameras, images, depths, workers))
