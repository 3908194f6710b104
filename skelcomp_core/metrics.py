"""Accuracy measures of tracking."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
IntArr = npt.NDArray[np.intp]


def bounding_ball(points: npt.ArrayLike, iterations: int = 200) -> tuple[F64, float]:
    """Centre and radius of the minimum bounding ball of (N, 3) points, within about 1%.

    Badoiu-Clarkson iterations: step towards the farthest point by 1/(i+1); the result encloses every
    point (the radius is the exact farthest distance from the final centre).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        raise ValueError("bounding_ball of no points")
    c = p.mean(axis=0)
    for i in range(1, iterations + 1):
        far = p[np.argmax(np.sum((p - c) ** 2, axis=1))]
        c = c + (far - c) / (i + 1)
    r = float(np.sqrt(np.max(np.sum((p - c) ** 2, axis=1))))
    return c, r


def normalized_joint_error(est: F64, truth: F64, radius_m: float) -> float:
    """The paper's e_t: mean joint distance between (J, 3) estimate and truth over the ball radius."""
    if est.shape != truth.shape:
        raise ValueError(f"joint arrays differ: {est.shape} vs {truth.shape}")
    return float(np.mean(np.linalg.norm(est - truth, axis=1)) / radius_m)


def psnr(mse: float, peak: float) -> float:
    """10 log10(peak^2 / mse); +inf for identical inputs."""
    return float("inf") if mse <= 0.0 else float(10.0 * np.log10(peak * peak / mse))


def luma(colors: npt.ArrayLike) -> F64:
    """(N,) BT.709 luma of (N, 3) RGB in 0..255."""
    c = np.asarray(colors, dtype=np.float64)
    out: F64 = 0.2126 * c[:, 0] + 0.7152 * c[:, 1] + 0.0722 * c[:, 2]
    return out


def _nearest_both_ways(a: npt.ArrayLike, b: npt.ArrayLike, what: str) -> tuple[F64, IntArr, F64, IntArr]:
    """Each point's nearest neighbour in the other cloud: (|a - nn_b(a)|, its index in b,
    |b - nn_a(b)|, its index in a)."""
    from scipy.spatial import cKDTree

    pa, pb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(pa) == 0 or len(pb) == 0:
        raise ValueError(f"{what} needs two non-empty clouds")
    dab, ib = cKDTree(pb).query(pa)
    dba, ia = cKDTree(pa).query(pb)
    return dab, ib, dba, ia


def _d1_mse(dab: F64, dba: F64) -> float:
    return max(float(np.mean(dab**2)), float(np.mean(dba**2)))


def _y_mse(ca: npt.ArrayLike, cb: npt.ArrayLike, ib: IntArr, ia: IntArr) -> float:
    ya, yb = luma(ca), luma(cb)
    return max(float(np.mean((ya - yb[ib]) ** 2)), float(np.mean((yb - ya[ia]) ** 2)))


def d1_psnr(a: npt.ArrayLike, b: npt.ArrayLike, peak_m: float) -> float:
    """MPEG D1 (point-to-point) geometry PSNR, symmetric as pc_error computes it.

    MSE = max(mean_a |a - nn_b(a)|^2, mean_b |b - nn_a(b)|^2); PSNR = 10 log10(3 peak^2 / MSE).
    The peak is stated by the caller (skelcomp uses the input's bounding-box diagonal, metres).
    """
    dab, _, dba, _ = _nearest_both_ways(a, b, "d1_psnr")
    return psnr(_d1_mse(dab, dba), np.sqrt(3.0) * peak_m)


def y_psnr(a: npt.ArrayLike, ca: npt.ArrayLike, b: npt.ArrayLike, cb: npt.ArrayLike) -> float:
    """Colour PSNR on luma between two coloured clouds, nearest neighbours both ways (max MSE)."""
    _, ib, _, ia = _nearest_both_ways(a, b, "y_psnr")
    return psnr(_y_mse(ca, cb, ib, ia), 255.0)


def d1_y_psnr(
    a: npt.ArrayLike, ca: npt.ArrayLike, b: npt.ArrayLike, cb: npt.ArrayLike, peak_m: float
) -> tuple[float, float]:
    """(d1_psnr, y_psnr) of b against a from one nearest-neighbour search each way."""
    dab, ib, dba, ia = _nearest_both_ways(a, b, "d1_y_psnr")
    return psnr(_d1_mse(dab, dba), np.sqrt(3.0) * peak_m), psnr(_y_mse(ca, cb, ib, ia), 255.0)


def ring_views(
    centre: npt.ArrayLike, views: int = 6, radius_m: float = 3.0, height_m: float = 0.0
) -> list[F64]:
    """T_world_camera (OpenCV) of `views` cameras 360/views degrees apart around `centre`, level."""
    c = np.asarray(centre, dtype=np.float64)
    out = []
    for k in range(views):
        a = 2 * np.pi * k / views
        eye = c + np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m])
        z = c - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
        out.append(T)
    return out


def splat(
    points: npt.ArrayLike, colors: npt.ArrayLike, T_world_camera: F64, width: int = 320, height: int = 240,
    focal_px: float = 262.5, radius_px: int = 1,
) -> npt.NDArray[np.uint8]:  # fmt: skip
    """Render a coloured cloud as z-buffered square splats of (2 radius + 1)^2 pixels; black background."""
    p = np.asarray(points, dtype=np.float64)
    col = np.asarray(colors, dtype=np.uint8)
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    pc = (p - t) @ R
    front = pc[:, 2] > 0.05
    pc, col = pc[front], col[front]
    u = np.rint(focal_px * pc[:, 0] / pc[:, 2] + (width - 1) / 2).astype(np.int64)
    v = np.rint(focal_px * pc[:, 1] / pc[:, 2] + (height - 1) / 2).astype(np.int64)
    offs = np.arange(-radius_px, radius_px + 1)
    du, dv = np.meshgrid(offs, offs)
    uu = (u[:, None] + du.reshape(1, -1)).reshape(-1)
    vv = (v[:, None] + dv.reshape(1, -1)).reshape(-1)
    src = np.repeat(np.arange(len(u)), du.size)
    ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    pix = vv[ok] * width + uu[ok]
    src = src[ok]
    order = np.lexsort((pc[src, 2], pix))  # by pixel, nearest first
    pix, src = pix[order], src[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    img = np.zeros((height * width, 3), np.uint8)
    img[pix[first]] = col[src[first]]
    return img.reshape(height, width, 3)


def render_psnr(
    a: npt.ArrayLike, ca: npt.ArrayLike, b: npt.ArrayLike, cb: npt.ArrayLike, views: int = 6
) -> float:
    """The paper's quality measure: both clouds rendered by the same splat renderer from `views`
    cameras 60 degrees apart around the input's centre; PSNR = 20 log10(255 / RMSE) per image,
    RMSE over all pixels and channels (with its 1/N), averaged over the views in dB."""
    pa = np.asarray(a, dtype=np.float64)
    centre = (pa.min(axis=0) + pa.max(axis=0)) / 2
    values = []
    for T in ring_views(centre, views):
        ia = splat(pa, ca, T).astype(np.float64)
        ib = splat(b, cb, T).astype(np.float64)
        values.append(psnr(float(np.mean((ia - ib) ** 2)), 255.0))
    return float(np.mean(values))
