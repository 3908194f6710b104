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

    def detect_views(self, images: list[npt.NDArray[np.uint8] | None]) -> tuple[F64, F64]:
        """Every view's keypoints: (V, 33, 2) and (V, 33); a missing image (None) sees nothing."""
        uv = np.zeros((len(images), N_LANDMARKS, 2))
        vis = np.zeros((len(images), N_LANDMARKS))
        for i, im in enumerate(images):
            if im is not None:
                uv[i], vis[i] = self.detect(im)
        return uv, vis

    def close(self) -> None:
        self._pose.close()


_detector: PoseDetector | None = None


def warm_up() -> None:
    """Load the model and run it once (the first run is when MediaPipe's C++ side prints, quieted in
    the main thread only). Does nothing without the model, or when it is loaded already."""
    global _detector
    if _detector is None and available():
        # MediaPipe starts its graph's threads here: they inherit this thread's signal mask, so with
        # SIGTERM and SIGINT blocked they never take the process's signals, and one that comes
        # meanwhile waits for the unblock below.
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
        try:
            _detector = PoseDetector()
            atexit.register(close)  # the graph's threads stopped before the interpreter's teardown
            _detector.detect(np.zeros((64, 64, 3), np.uint8))
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def close() -> None:
    """Close the model, if it was loaded (its graph's threads stop here, not at exit)."""
    global _detector
    if _detector is not None:
        _detector.close()
        _detector = None


def landmarks(
    cameras: list[Camera],
    images: list[npt.NDArray[np.uint8] | None],
    depths: list[npt.NDArray[np.uint16] | None] | None = None,
) -> Landmarks:
    """Every cluster's keypoints, triangulated (one detector per process, made on first use); with
    the depth images, inside the person's silhouettes."""
    warm_up()
    assert _detector is not None
    uv, vis = _detector.detect_views(images)
    sil = Silhouettes.of(depths) if depths is not None else None
    return triangulate(projection_matrices(cameras), uv, vis, silhouettes=sil)


def estimate(
    cameras: list[Camera],
    images: list[npt.NDArray[np.uint8] | None],
    depths: list[npt.NDArray[np.uint16] | None],
    cloud: FusedCloud,
    method: str = "auto",
) -> InitResult:
    """The frame's skeleton by `method` (METHODS), from its colour and depth images and their fused
    cloud. keypoints without the pose model installed is a RuntimeError naming the fix; InitError
    (from the core) when the frame shows no person."""
    if method not in METHODS:
        raise ValueError(f"unknown init method {method!r}: use {', '.join(METHODS)}")
    if method == "geometry" or (method == "auto" and not available()):
        return initialize(cloud)
    if not available():
        raise RuntimeError(
            "the keypoints method needs the pose model: run scripts/setup.sh (it installs mediapipe)"
        )
    return initialize_from_landmarks(cloud, landmarks(cameras, images, depths))
