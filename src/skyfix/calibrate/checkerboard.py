"""Lens intrinsics from checkerboard (or any known planar target) views through the fish-eye.

Two solvers of the same Kannala-Brandt model:

* ``opencv``: ``cv2.fisheye.calibrate``. Its model is the same polynomial, but its
  initialization and projection assume every point is in front of the camera (theta < 90
  degrees), so it cannot calibrate a lens wider than 180 degrees from points beyond 90.
* ``lsq``: the project's own :class:`skyfix.camera.KannalaBrandt` (theta = atan2(rho, z),
  valid beyond 90 degrees) fitted by ``scipy.optimize.least_squares`` over intrinsics and
  every view's pose, with a sparse Jacobian. Poses start from a ray homography (the plane
  seen as rays, not as pixels of a pinhole), so boards beside or behind the lens plane work.

``auto`` uses OpenCV when it succeeds and every corner is within 90 degrees of the axis,
else ``lsq``. Every result reports the reprojection RMS, parameter sigmas from the Jacobian
(scaled by the reduced chi-square) and a leave-one-view-out cross-validation residual: each
view's corners reprojected with intrinsics fitted without that view (its pose refitted
alone), which exposes over-fitting that a low RMS hides.

Corner sets come from images (``detect_corners``: ``cv2.findChessboardCornersSB``) or from
files (``read_corners``): OpenCV FileStorage XML/YAML with ``image_points`` and
``object_points`` / ``grid_points`` / ``board_width, board_height, square_size`` (as
OpenCV's calibration sample writes them), or a CSV with ``view, u_px, v_px, x_m, y_m[, z_m]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from skyfix.calibrate._io import read_numeric_csv
from skyfix.camera import KannalaBrandt
from skyfix.errors import DataError, GeometryError, SkyfixError

__all__ = ["CornerSet", "read_corners", "write_corners_filestorage", "detect_corners",
           "CheckerboardResult", "calibrate_checkerboard", "board_points"]


@dataclass
class CornerSet:
    """Corresponding target points (object, metres) and image points (px), per view."""

    object_points: list          # list of (M_i, 3) float arrays
    image_points: list           # list of (M_i, 2) float arrays
    names: list = field(default_factory=list)
    image_size: tuple[int, int] | None = None   # (width, height)

    def __post_init__(self) -> None:
        if not self.names:
            self.names = [f"view{i}" for i in range(len(self.image_points))]
        if len(self.object_points) != len(self.image_points):
            raise GeometryError("object_points and image_points need one entry per view")
        for i, (o, p) in enumerate(zip(self.object_points, self.image_points)):
            if len(o) != len(p):
                raise GeometryError(f"view {self.names[i]}: {len(o)} object points but "
                                    f"{len(p)} image points")

    def __len__(self) -> int:
        return len(self.image_points)

    def subset(self, idx) -> "CornerSet":
        idx = list(idx)
        return CornerSet([self.object_points[i] for i in idx],
                         [self.image_points[i] for i in idx],
                         [self.names[i] for i in idx], self.image_size)


def board_points(cols: int, rows: int, square_m: float) -> np.ndarray:
    """Inner-corner grid (cols*rows, 3) in OpenCV's order (row by row), z = 0, metres."""
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([j.ravel() * square_m, i.ravel() * square_m, np.zeros(cols * rows)], -1)


# Reading and writing corner files --------------------------------------------------------

def _fs_views(node, channels: int, path, key) -> list:
    if node.isSeq():
        out = []
        for i in range(node.size()):
            out.append(_fs_mat(node.at(i), channels, path, f"{key}[{i}]"))
        return out
    a = _fs_mat(node, channels, path, key)
    if a.ndim == 2:  # one view
        return [a]
    return [a[i] for i in range(a.shape[0])]


def _fs_mat(node, channels: int, path, key) -> np.ndarray:
    m = node.mat()
    if m is None:
        raise DataError(path, f"key '{key}': expected a matrix of {channels}-channel points")
    m = np.asarray(m, float)
    if m.ndim == 3 and m.shape[-1] == channels:        # rows x cols x channels
        return m.reshape(m.shape[0], -1, channels) if m.shape[0] > 1 and m.shape[1] > 1 \
            else m.reshape(-1, channels)
    if m.ndim == 2 and m.shape[-1] == channels:        # N x channels
        return m
    if m.ndim == 2 and m.shape[0] == channels:
        return m.T
    raise DataError(path, f"key '{key}': expected {channels}-channel points, got an array "
                    f"of shape {m.shape}")


def read_corners(path: str | Path) -> CornerSet:
    """Read corners from an OpenCV FileStorage (.xml/.yml/.yaml/.json) or a CSV file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    if path.suffix.lower() == ".csv":
        return _read_corners_csv(path)
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise DataError(path, f"not a readable OpenCV FileStorage file: {exc}") from None
    if not fs.isOpened():
        raise DataError(path, "not a readable OpenCV FileStorage file (XML/YAML/JSON)")
    try:
        node = fs.getNode("image_points")
        if node.empty():
            raise DataError(path, "missing key 'image_points' (expected the detected corners, "
                            "one row per view)")
        img = _fs_views(node, 2, path, "image_points")
        obj_node = fs.getNode("object_points")
        if obj_node.empty():
            obj_node = fs.getNode("grid_points")
        if not obj_node.empty():
            obj = _fs_views(obj_node, 3, path, "object_points")
            if len(obj) == 1 and len(img) > 1:
                obj = obj * len(img)
        else:
            bw, bh, sq = (fs.getNode(k) for k in ("board_width", "board_height", "square_size"))
            if bw.empty() or bh.empty() or sq.empty():
                raise DataError(path, "missing object points: expected 'object_points', "
                                "'grid_points' or 'board_width', 'board_height', 'square_size'")
            grid = board_points(int(bw.real()), int(bh.real()), float(sq.real()))
            obj = [grid] * len(img)
        size = None
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        if not w.empty() and not h.empty():
            size = (int(w.real()), int(h.real()))
    finally:
        fs.release()
    if len(obj) != len(img):
        raise DataError(path, f"{len(img)} views of image points but {len(obj)} of object points")
    for i, (o, p) in enumerate(zip(obj, img)):
        if len(o) != len(p):
            raise DataError(path, f"view {i}: {len(p)} image points but {len(o)} object points")
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(p))):
            raise DataError(path, f"view {i}: points must be finite numbers")
    return CornerSet([np.asarray(o, float) for o in obj], [np.asarray(p, float) for p in img],
                     image_size=size)


def _read_corners_csv(path: Path) -> CornerSet:
    t = read_numeric_csv(path, ("view", "u_px", "v_px", "x_m", "y_m"), optional=("z_m",),
                         text=("view",), min_rows=4)
    z = np.nan_to_num(t.get("z_m", np.zeros(t["u_px"].size)))
    names = list(dict.fromkeys(t["view"]))
    obj, img = [], []
    for n in names:
        s = t["view"] == n
        obj.append(np.stack([t["x_m"][s], t["y_m"][s], z[s]], -1))
        img.append(np.stack([t["u_px"][s], t["v_px"][s]], -1))
    return CornerSet(obj, img, [str(n) for n in names])


def write_corners_filestorage(cs: CornerSet, path: str | Path) -> Path:
    """Write corners as OpenCV FileStorage (``image_points`` N x M 2-channel, and
    ``object_points`` likewise 3-channel); all views must have the same number of points."""
    import cv2

    path = Path(path)
    m = {len(p) for p in cs.image_points}
    if len(m) != 1:
        raise GeometryError("write_corners_filestorage needs the same point count in every view")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("nframes", len(cs))
    if cs.image_size:
        fs.write("image_width", int(cs.image_size[0]))
        fs.write("image_height", int(cs.image_size[1]))
    fs.write("image_points", np.stack(cs.image_points).astype(np.float32))
    fs.write("object_points", np.stack(cs.object_points).astype(np.float32))
    fs.release()
    return path


def detect_corners(images: Sequence[str | Path], board: tuple[int, int], square_m: float
                   ) -> CornerSet:
    """Find the inner corners (cols, rows) of a checkerboard in each image.

    ``cv2.findChessboardCornersSB`` (robust to fish-eye distortion), falling back to
    ``findChessboardCorners`` + ``cornerSubPix``. Images where the board is not found are
    skipped and named in a warning; no image at all is a DataError.
    """
    import logging

    import cv2

    log = logging.getLogger(__name__)
    cols, rows = board
    grid = board_points(cols, rows, square_m)
    obj, img, names = [], [], []
    size = None
    for p in images:
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise DataError(p, "not a readable image")
        if size is None:
            size = (g.shape[1], g.shape[0])
        elif size != (g.shape[1], g.shape[0]):
            raise DataError(p, f"image size {g.shape[1]}x{g.shape[0]} differs from the first "
                            f"image's {size[0]}x{size[1]}")
        ok, corners = cv2.findChessboardCornersSB(g, (cols, rows), flags=cv2.CALIB_CB_ACCURACY)
        if not ok:
            ok, corners = cv2.findChessboardCornersSB(
                g, (cols, rows), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            ok, corners = cv2.findChessboardCorners(g, (cols, rows))
            if ok:
                corners = cv2.cornerSubPix(
                    g, corners, (5, 5), (-1, -1),
                    (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3))
        if not ok:
            log.warning("%s: checkerboard %dx%d not found; skipped", p, cols, rows)
            continue
        obj.append(grid)
        img.append(corners.reshape(-1, 2).astype(float))
        names.append(Path(p).name)
    if not img:
        raise DataError(None, f"no {cols}x{rows} checkerboard found in any of {len(images)} "
                        "image(s): check --board (inner corners, cols x rows)")
    return CornerSet(obj, img, names, size)


# Model -----------------------------------------------------------------------------------

def _kb_dist(th, k):
    t2 = th * th
    return th * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _project(intr: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, X: np.ndarray):
    """KB projection of object points X (M, 3) for one pose; theta valid beyond 90 deg."""
    fx, fy, cx, cy = intr[:4]
    k = intr[4:8]
    R = Rotation.from_rotvec(rvec).as_matrix()
    Xc = X @ R.T + tvec
    rho = np.hypot(Xc[:, 0], Xc[:, 1])
    th = np.arctan2(rho, Xc[:, 2])
    d = _kb_dist(th, k)
    s = np.where(rho > 0, d / np.where(rho > 0, rho, 1.0), 0.0)
    return np.stack([fx * s * Xc[:, 0] + cx, fy * s * Xc[:, 1] + cy], -1)


def _backproject(intr, uv: np.ndarray) -> np.ndarray:
    lens = KannalaBrandt(fx=intr[0], fy=intr[1], cx_px=intr[2], cy_px=intr[3],
                         k=tuple(intr[4:8]), max_theta_deg=1.0)
    return lens.pixel_to_ray(uv[:, 0], uv[:, 1])


def _pose_from_rays(X: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (rvec, tvec) with d ~ R X + t, from unit rays (valid for rays beyond 90 deg)."""
    Xm = X.mean(0)
    _, sv, Vt = np.linalg.svd(X - Xm, full_matrices=False)
    planar = sv[2] < 1e-6 * max(sv[0], 1e-12)
    if planar:
        # plane coordinates (a, b) in the target's own plane basis
        B = Vt[:2].T                                  # (3, 2)
        ab = (X - Xm) @ B
        P = np.c_[ab, np.ones(len(X))]                # (M, 3)
        # d x (H p) = 0 -> two rows per point
        H = _dlt_null_vector(d, P).reshape(3, 3)
        lam = 2.0 / (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
        H = H * lam
        if np.sum(np.einsum("ij,ij->i", d, P @ H.T)) < 0:
            H = -H
        r1, r2, t0 = H[:, 0], H[:, 1], H[:, 2]
        Rp = np.column_stack([r1, r2, np.cross(r1, r2)])
        U, _, Wt = np.linalg.svd(Rp)
        Rp = U @ np.diag([1, 1, np.linalg.det(U @ Wt)]) @ Wt
        # target frame -> plane frame: a = B^T (X - Xm); X_cam = Rp [a, b, 0] + t0
        Bfull = np.column_stack([B, np.cross(B[:, 0], B[:, 1])])
        R = Rp @ Bfull.T
        t = t0 - R @ Xm
    else:
        Ph = np.c_[X, np.ones(len(X))]
        P = _dlt_null_vector(d, Ph).reshape(3, 4)
        if np.sum(np.einsum("ij,ij->i", d, Ph @ P.T)) < 0:
            P = -P
        U, s, Wt = np.linalg.svd(P[:, :3])
        R = U @ np.diag([1, 1, np.linalg.det(U @ Wt)]) @ Wt
        t = P[:, 3] / s.mean()
    return Rotation.from_matrix(R).as_rotvec(), t


def _fit(cs: CornerSet, intr0: np.ndarray, poses0: list | None, *, fix_intrinsics=False,
         equal_focal=False, fix_k: int = 0):
    """Joint least squares; returns (intr, poses, result)."""
    n = len(cs)
    if poses0 is None:
        poses0 = [_pose_from_rays(X, _backproject(intr0, uv))
                  for X, uv in zip(cs.object_points, cs.image_points)]
    free_intr = [] if fix_intrinsics else ([0, 2, 3] if equal_focal else [0, 1, 2, 3]) + \
        list(range(4, 8 - fix_k))
    n_i = len(free_intr)
    x0 = np.concatenate([intr0[free_intr]] + [np.r_[r, t] for r, t in poses0])
    counts = [len(p) for p in cs.image_points]
    offsets = np.r_[0, np.cumsum(counts)] * 2
    m_res = offsets[-1]
    if m_res <= x0.size:
        raise SkyfixError(f"checkerboard: {m_res // 2} corners cannot determine {x0.size} "
                          "parameters (intrinsics and one pose per view)")
    obs = np.concatenate([p.ravel() for p in cs.image_points])

    def intr_of(x):
        intr = intr0.copy()
        intr[free_intr] = x[:n_i]
        if equal_focal:
            intr[1] = intr[0]
        return intr

    def model(x):
        intr = intr_of(x)
        out = [_project(intr, x[n_i + 6 * i:n_i + 6 * i + 3], x[n_i + 6 * i + 3:n_i + 6 * i + 6],
                        X).ravel() for i, X in enumerate(cs.object_points)]
        return np.concatenate(out)

    def resid(x):
        return np.nan_to_num(model(x) - obs, nan=1e4)

    def jac(x):
        # central differences, the 6 pose columns of all views perturbed at once (their
        # rows are disjoint): 2 * (n_intrinsics + 6) model evaluations per Jacobian
        J = np.zeros((m_res, x.size))
        for j in range(n_i):
            h = 1e-6 * max(1.0, abs(x[j]))
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            J[:, j] = (model(xp) - model(xm)) / (2 * h)
        for c in range(6):
            cols = n_i + 6 * np.arange(n) + c
            h = 1e-7 * np.maximum(1.0, np.abs(x[cols]))
            xp, xm = x.copy(), x.copy()
            xp[cols] += h
            xm[cols] -= h
            diff = model(xp) - model(xm)
            for i in range(n):
                rows = slice(offsets[i], offsets[i + 1])
                J[rows, cols[i]] = diff[rows] / (2 * h[i])
        return np.nan_to_num(J)

    res = least_squares(resid, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-10,
                        max_nfev=200)
    intr = intr_of(res.x)
    poses = [(res.x[n_i + 6 * i:n_i + 6 * i + 3], res.x[n_i + 6 * i + 3:n_i + 6 * i + 6])
             for i in range(n)]
    return intr, poses, res, free_intr


@dataclass
class CheckerboardResult:
    """A checkerboard calibration.

    ``lens``: the fitted :class:`KannalaBrandt`; ``method``: ``opencv`` or ``lsq``;
    ``rms_px``: reprojection RMS (2-D distance) over all corners; ``per_view_rms_px``;
    ``sigmas``: 1-sigma of fx, fy, cx, cy, k1..k4; ``cv_rms_px``: leave-one-view-out
    held-out RMS (None if not computed), ``cv_per_view_px``; ``max_theta_deg``: largest
    corner angle from the axis; ``opencv``: OpenCV's own result where it ran.
    """

    lens: KannalaBrandt
    method: str
    rms_px: float
    per_view_rms_px: dict
    sigmas: dict
    cv_rms_px: float | None
    cv_per_view_px: dict
    max_theta_deg: float
    n_views: int
    n_points: int
    opencv: dict | None = None
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"method": self.method, "lens": {**self.lens.to_dict(),
                                                 "max_theta_deg": self.lens.max_theta_deg},
                "rms_px": self.rms_px, "per_view_rms_px": self.per_view_rms_px,
                "sigmas": self.sigmas, "cv_rms_px": self.cv_rms_px,
                "cv_per_view_px": self.cv_per_view_px, "max_theta_deg": self.max_theta_deg,
                "n_views": self.n_views, "n_points": self.n_points, "opencv": self.opencv,
                "notes": self.notes}


def _opencv_fisheye(cs: CornerSet, size: tuple[int, int], intr0: np.ndarray | None):
    import cv2

    obj = [np.asarray(o, np.float64).reshape(1, -1, 3) for o in cs.object_points]
    img = [np.asarray(p, np.float64).reshape(1, -1, 2) for p in cs.image_points]
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    K = np.eye(3)
    D = np.zeros((4, 1))
    if intr0 is not None:
        K = np.array([[intr0[0], 0, intr0[2]], [0, intr0[1], intr0[3]], [0, 0, 1.0]])
        D = np.asarray(intr0[4:8], float).reshape(4, 1)
        flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(obj, img, tuple(map(int, size)), K, D,
                                                    flags=flags, criteria=crit)
    intr = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.ravel(D)], float)
    poses = [(np.ravel(r).astype(float), np.ravel(t).astype(float)) for r, t in zip(rvecs, tvecs)]
    return float(rms), intr, poses


def _initial_intrinsics(cs: CornerSet, size, fov_deg: float, center_px=None) -> np.ndarray:
    w, h = size
    cx, cy = center_px if center_px is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    f = (min(w, h) / 2.0) / math.radians(fov_deg / 2.0)
    return np.array([f, f, cx, cy, 0.0, 0.0, 0.0, 0.0])


def _view_thetas(intr, poses, cs):
    out = []
    for (r, t), X in zip(poses, cs.object_points):
        Xc = X @ Rotation.from_rotvec(r).as_matrix().T + t
        out.append(np.degrees(np.arctan2(np.hypot(Xc[:, 0], Xc[:, 1]), Xc[:, 2])))
    return np.concatenate(out)


def _rms_views(intr, poses, cs):
    per = []
    allr = []
    for (r, t), X, uv in zip(poses, cs.object_points, cs.image_points):
        e = np.hypot(*(_project(intr, r, t, X) - uv).T)
        per.append(float(np.sqrt(np.mean(e ** 2))))
        allr.append(e)
    allr = np.concatenate(allr)
    return float(np.sqrt(np.mean(allr ** 2))), per


def _solve(cs, size, method, fov_deg, center_px, equal_focal, fix_k, intr_init=None):
    """One calibration by ``method``; returns (intr, poses, used_method, opencv_info, notes)."""
    notes = []
    info = None
    if method in ("auto", "opencv"):
        try:
            rms_cv, intr_cv, poses_cv = _opencv_fisheye(cs, size, intr_init)
            th = _view_thetas(intr_cv, poses_cv, cs)
            info = {"rms_px": rms_cv, "fx": intr_cv[0], "fy": intr_cv[1], "cx_px": intr_cv[2],
                    "cy_px": intr_cv[3], "k": intr_cv[4:].tolist(), "max_theta_deg": float(th.max())}
            ok = bool(np.all(np.isfinite(intr_cv))) and th.max() < 90.0
            if ok or method == "opencv":
                return intr_cv, poses_cv, "opencv", info, notes
            notes.append(f"OpenCV fisheye put corners {th.max():.1f} deg off axis (its model "
                         "needs < 90): refitted with the project's own model")
        except Exception as exc:  # cv2.error: OpenCV could not calibrate these views
            if method == "opencv":
                raise SkyfixError(f"OpenCV fisheye calibration failed: {exc}".strip()) from None
            notes.append("OpenCV fisheye calibration failed "
                         f"({str(exc).strip().splitlines()[-1] if str(exc).strip() else exc}); "
                         "used the project's own least-squares fit")
    intr0 = intr_init if intr_init is not None else _initial_intrinsics(cs, size, fov_deg, center_px)
    intr, poses, _, _ = _fit(cs, intr0, None, equal_focal=equal_focal, fix_k=fix_k)
    return intr, poses, "lsq", info, notes


def calibrate_checkerboard(cs: CornerSet, *, image_size: tuple[int, int] | None = None,
                           method: str = "auto", fov_deg: float = 180.0,
                           center_px: tuple[float, float] | None = None,
                           equal_focal: bool = False, fix_k: int = 0,
                           cross_validate: bool = True) -> CheckerboardResult:
    """Calibrate the Kannala-Brandt intrinsics from corner views.

    Parameters
    ----------
    cs : corner views (at least 3 for cross-validation)
    image_size : (width, height) px; default ``cs.image_size``
    method : ``auto``, ``opencv`` or ``lsq`` (see module docstring)
    fov_deg : full field of view guess, for the ``lsq`` starting focal length
    center_px : starting centre (default: image centre)
    equal_focal : fit one focal length (fx = fy)
    fix_k : hold the last ``fix_k`` of k1..k4 at zero (fewer views / narrower coverage)
    cross_validate : compute the leave-one-view-out held-out residual
    """
    if method not in ("auto", "opencv", "lsq"):
        raise ValueError(f"method must be auto, opencv or lsq, got {method!r}")
    size = image_size or cs.image_size
    if size is None:
        raise SkyfixError("checkerboard: the image size is unknown (give --image-size W H)")
    if len(cs) < 2:
        raise SkyfixError(f"checkerboard: need at least 2 views, got {len(cs)}")
    intr, poses, used, info, notes = _solve(cs, size, method, fov_deg, center_px, equal_focal,
                                            fix_k)
    # Jacobian-based sigmas at the solution, from the joint problem (poses free)
    _, _, res, free = _fit(cs, intr, poses, equal_focal=equal_focal, fix_k=fix_k)
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    dof = max(res.fun.size - res.x.size, 1)
    chi2 = float(np.sum(res.fun ** 2) / dof)
    names_all = ["fx", "fy", "cx_px", "cy_px", "k1", "k2", "k3", "k4"]
    sigmas = {}
    try:
        cov = np.linalg.pinv(J.T @ J) * chi2
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        for j, i in enumerate(free):
            sigmas[names_all[i]] = float(sd[j])
        if equal_focal:
            sigmas["fy"] = sigmas["fx"]
    except np.linalg.LinAlgError:
        pass
    rms, per = _rms_views(intr, poses, cs)
    th = _view_thetas(intr, poses, cs)
    max_theta = float(th.max())
    lens = _make_lens(intr, max(max_theta, 1.0), notes)
    cv_rms, cv_per = None, {}
    if cross_validate and len(cs) >= 3:
        held = []
        for i in range(len(cs)):
            rest = cs.subset([j for j in range(len(cs)) if j != i])
            try:
                intr_i, _, _, _, _ = _solve(rest, size, "opencv" if used == "opencv" else "lsq",
                                            fov_deg, center_px, equal_focal, fix_k,
                                            intr_init=intr)
            except SkyfixError as exc:
                notes.append(f"cross-validation without {cs.names[i]} failed: {exc}")
                continue
            one = cs.subset([i])
            _, pose_i, _, _ = _fit(one, intr_i, None, fix_intrinsics=True)
            e = np.hypot(*(_project(intr_i, *pose_i[0], one.object_points[0])
                           - one.image_points[0]).T)
            cv_per[cs.names[i]] = float(np.sqrt(np.mean(e ** 2)))
            held.append(e)
        if held:
            allh = np.concatenate(held)
            cv_rms = float(np.sqrt(np.mean(allh ** 2)))
    return CheckerboardResult(lens, used, rms, dict(zip(cs.names, per)), sigmas, cv_rms, cv_per,
                              max_theta, len(cs), int(sum(len(p) for p in cs.image_points)),
                              info, notes)


def _dlt_null_vector(d: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Least-squares null vector of the DLT system ``d x (M p) = 0`` (two rows per point).

    ``d`` (M, 3) unit rays, ``P`` (M, k) homogeneous target points; returns M flattened (3k,).
    """
    z = np.zeros_like(P)
    dx, dy, dz = d[:, :1], d[:, 1:2], d[:, 2:3]
    A = np.vstack([np.hstack([z, -dz * P, dy * P]), np.hstack([dz * P, z, -dx * P])])
    return np.linalg.svd(A, full_matrices=False)[2][-1]


def _make_lens(intr, max_theta_deg, notes) -> KannalaBrandt:
    kw = dict(fx=float(intr[0]), fy=float(intr[1]), cx_px=float(intr[2]), cy_px=float(intr[3]),
              k=tuple(float(v) for v in intr[4:8]))
    lim = float(math.ceil(max_theta_deg))
    top = lim
    while lim > 1:
        try:
            lens = KannalaBrandt(**kw, max_theta_deg=lim)
        except GeometryError:
            lim -= 1.0
            continue
        if lim < top:
            notes.append(f"the fitted polynomial stops increasing past {lim:g} deg, below the "
                         f"corners' {top:g} deg: max_theta_deg limited to {lim:g}")
        return lens
    raise SkyfixError("checkerboard: the fitted distortion polynomial is not monotonic; "
                      "add views nearer the image edge or fix higher k (--fix-k)")
