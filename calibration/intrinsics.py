"""Intrinsic calibration of one camera from views of a board.

Detection: ChArUco corners with their ids (``cv2.aruco.CharucoDetector``, which refines each
corner with a window bounded by the distance to the nearest marker corner), or chessboard
corners (``cv2.findChessboardCorners``) refined by ``cv2.cornerSubPix`` with a half-window that
follows the corner spacing in pixels: a window that reaches the neighbouring corners pulls
the estimate towards them (OpenCV's 11 px default on 21-24 px spacings biases corners; the
real-data test shows the RMS dropping from 0.39 to ~0.18 px).

Calibration: ``cv2.calibrateCameraExtended`` (Z. Zhang, "A flexible new technique for camera
calibration", IEEE TPAMI 22(11), 2000: closed-form start from the board homographies, then
Levenberg-Marquardt on the reprojection error with OpenCV's distortion model), which also
returns per-view RMS errors and the standard deviations of the parameters (from the inverse
normal matrix scaled by the residual variance). Views whose error is far above the median
(``reject_factor`` x the median and at least ``reject_min_px`` above it) are dropped one at a
time, worst first, each with its reason, and the camera is recalibrated.
"""

from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import yaml

from calibration.boards import Board
from calibration.camera import Camera
from pipeline.io import atomic_write_text

INTRINSICS_FORMAT = "cathtrack-intrinsics/1"

# Distortion models: which of OpenCV's [k1, k2, p1, p2, k3] are estimated (the rest are zero).
DISTORTION_MODELS: dict[str, int] = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2k3": cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p1p2": cv2.CALIB_FIX_K3,
    "k1k2p1p2k3": 0,
}
DEFAULT_MODEL = "k1k2p1p2k3"
_ALWAYS_FIXED = cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6
STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
MIN_CORNERS = 6


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


# ----------------------------------------------------------------------------- detection
@dataclass
class Detection:
    """Board corners found in one image: ``ids`` (N,) into ``board.corners_board`` and
    ``corners_px`` (N, 2) with pixel centres at integer coordinates."""

    image: str
    image_size: tuple[int, int]
    ids: np.ndarray
    corners_px: np.ndarray
    window_px: int | None = None

    def object_points(self, board: Board) -> np.ndarray:
        return board.object_points(self.ids)

    def to_dict(self) -> dict:
        return {
            "image": self.image,
            "image_size": list(self.image_size),
            "window_px": self.window_px,
            "ids": [int(i) for i in self.ids],
            "corners_px": np.round(self.corners_px, 4).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Detection:
        return cls(
            image=d["image"],
            image_size=tuple(d["image_size"]),
            ids=np.asarray(d["ids"], dtype=int),
            corners_px=np.asarray(d["corners_px"], dtype=np.float64).reshape(-1, 2),
            window_px=d.get("window_px"),
        )


def subpix_half_window(corners_grid: np.ndarray) -> int:
    """Half-window (px) for ``cornerSubPix`` from the smallest spacing of neighbouring corners.

    ``corners_grid`` is (rows, cols, 2). 0.3 x spacing keeps the (2w+1)² window well inside the
    neighbouring corners also under perspective foreshortening; 2 px minimum for the gradients.
    """
    dx = np.linalg.norm(np.diff(corners_grid, axis=1), axis=2).min()
    dy = np.linalg.norm(np.diff(corners_grid, axis=0), axis=2).min()
    return int(np.clip(np.floor(0.3 * min(dx, dy)), 2, 25))


def _gray(image: np.ndarray | str | os.PathLike, name: str) -> np.ndarray:
    if isinstance(image, (str, os.PathLike)):
        img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"cannot read image {image}")
    else:
        img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise ValueError(f"{name}: unsupported image type {img.dtype}")
    return img


def _canonical_chessboard_order(gray: np.ndarray, grid: np.ndarray, board: Board) -> np.ndarray:
    """Put chessboard corner 0 at the board's origin whichever way the board was seen.

    ``findChessboardCorners`` may return the grid rotated by 180 deg; two cameras seeing the
    board from different sides then disagree on the ids. With an odd ``sx + sy`` the colours
    break the symmetry: square (1, 1), between corners (0, 0) and (1, 1), is black (the
    board's top-left square is black, as OpenCV prints it), square (2, 1) white. Boards
    with an even ``sx + sy`` look the same turned round; their order stays as found.
    """
    sx, sy = board.squares
    if (sx + sy) % 2 == 0:
        return grid.reshape(-1, 2)

    def shade(i: int) -> float:
        q = grid[:2, i : i + 2].reshape(-1, 2)  # the 4 corners around square (i + 1, 1)
        c = q.mean(axis=0)
        r = max(1, int(0.15 * np.linalg.norm(q[0] - q[3])))
        x, y = (int(v) for v in np.rint(c))
        patch = gray[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
        return float(patch.mean()) if patch.size else 0.0

    if shade(0) > shade(1):  # square (1, 1) lighter than (2, 1): seen turned by 180 deg
        grid = grid[::-1, ::-1]
    return np.ascontiguousarray(grid.reshape(-1, 2))


def charuco_detector(board: Board) -> cv2.aruco.CharucoDetector:
    """A ``CharucoDetector`` whose corner refinement runs to convergence.

    The detector refines every ChArUco corner with ``cornerSubPix`` in a window bounded by
    the nearest marker corners; OpenCV's default stop (0.1 px change, 30 iterations) leaves
    corners a few hundredths of a pixel short, so it is tightened here.
    """
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMaxIterations = 100
    params.cornerRefinementMinAccuracy = 1e-3
    return cv2.aruco.CharucoDetector(board.cv_board(), cv2.aruco.CharucoParameters(), params)


def detect(
    board: Board,
    image: np.ndarray | str | os.PathLike,
    name: str | None = None,
    *,
    half_window_px: int | None = None,
    subpix_criteria=SUBPIX_CRITERIA,
) -> tuple[Detection | None, str]:
    """Find ``board`` in one image. Returns ``(detection, "")`` or ``(None, reason)``.

    ``half_window_px`` (chessboard only) overrides the spacing-following sub-pixel window,
    e.g. 11 to reproduce OpenCV's sample.
    """
    name = name or (str(image) if isinstance(image, (str, os.PathLike)) else "<image>")
    gray = _gray(image, name)
    size = (gray.shape[1], gray.shape[0])
    if board.type == "chessboard":
        nx, ny = board.inner_corners
        flags = (
            cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        )
        ok, corners = cv2.findChessboardCorners(gray, (nx, ny), flags=flags)
        if not ok:
            return None, f"no {nx}x{ny} inner-corner chessboard found"
        corners = corners.reshape(-1, 1, 2).astype(np.float32)
        w = half_window_px or subpix_half_window(corners.reshape(ny, nx, 2))
        cv2.cornerSubPix(gray, corners, (w, w), (-1, -1), subpix_criteria)
        corners = _canonical_chessboard_order(gray, corners.reshape(ny, nx, 2), board)
        ids = np.arange(nx * ny)
        return Detection(name, size, ids, corners.reshape(-1, 2).astype(np.float64), w), ""
    det = charuco_detector(board)
    cc, ci, _mc, mi = det.detectBoard(gray)
    n_markers = 0 if mi is None else len(mi)
    if ci is None or len(ci) == 0:
        if n_markers == 0:
            return None, f"no {board.dictionary} markers found"
        # markers but no corners: often the pre-4.6 pattern of boards with an even row count
        other = replace(board, legacy_pattern=not board.legacy_pattern)
        _, ci2, _, _ = charuco_detector(other).detectBoard(gray)
        hint = (
            f"; with legacy_pattern: {str(other.legacy_pattern).lower()} the board is found"
            if ci2 is not None and len(ci2) >= MIN_CORNERS
            else " (does the board file match: squares, dictionary?)"
        )
        return None, f"{n_markers} markers of {board.dictionary} found but no ChArUco corners{hint}"
    ids = ci.ravel().astype(int)
    if ids.max() >= board.n_corners:
        return None, f"corner id {ids.max()} beyond the board's {board.n_corners} corners"
    if len(ids) < MIN_CORNERS:
        return None, f"only {len(ids)} ChArUco corners (need >= {MIN_CORNERS})"
    if board.cv_board().checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None, f"the {len(ids)} ChArUco corners found are collinear"
    corners, w = refine_charuco_corners(gray, cc.reshape(-1, 2), _mc, subpix_criteria)
    return Detection(name, size, ids, corners, w), ""


def refine_charuco_corners(
    gray: np.ndarray, corners: np.ndarray, marker_corners, criteria=SUBPIX_CRITERIA
) -> tuple[np.ndarray, int]:
    """Re-refine ChArUco corners with a half-window that follows the local geometry.

    The window of each corner is half the image distance to the nearest marker corner (and at
    most 0.3 x the distance to the nearest other board corner): markers entering the window
    pull the corner. OpenCV's own window allows more, which on strongly tilted views (45-50
    deg) left errors up to 0.8 px in the synthetic tests; with this rule the worst corner is
    below 0.1 px. Returns the corners (N, 2) and the median half-window (px).
    """
    cc = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    M = np.concatenate([np.asarray(m).reshape(-1, 2) for m in marker_corners])
    d_marker = np.linalg.norm(cc[:, None] - M[None], axis=2).min(axis=1)
    D = np.linalg.norm(cc[:, None] - cc[None], axis=2)
    np.fill_diagonal(D, np.inf)
    d_corner = D.min(axis=1)
    wins = np.clip(np.floor(np.minimum(0.5 * d_marker, 0.3 * d_corner)), 2, 25).astype(int)
    out = cc.astype(np.float32).reshape(-1, 1, 2)
    for w in np.unique(wins):
        sel = np.flatnonzero(wins == w)
        pts = out[sel].copy()
        cv2.cornerSubPix(gray, pts, (int(w), int(w)), (-1, -1), criteria)
        out[sel] = pts
    return out.reshape(-1, 2).astype(np.float64), int(np.median(wins))


def detect_images(
    board: Board,
    images: list,
    *,
    names: list[str] | None = None,
    half_window_px: int | None = None,
    subpix_criteria=SUBPIX_CRITERIA,
) -> tuple[list[Detection], dict[str, str]]:
    """Detect the board in every image. Returns the detections and ``{image: reason}`` of the
    images without a usable board. Raises ``ValueError`` if the images differ in size or if no
    image holds the board."""
    names = names or [
        str(im) if isinstance(im, (str, os.PathLike)) else f"image{k:03d}"
        for k, im in enumerate(images)
    ]
    if len(names) != len(images):
        raise ValueError("names and images differ in length")
    if not images:
        raise ValueError("no images given")
    dets: list[Detection] = []
    missing: dict[str, str] = {}
    sizes: dict[tuple[int, int], list[str]] = {}
    for im, name in zip(images, names, strict=False):
        gray = _gray(im, name)
        sizes.setdefault((gray.shape[1], gray.shape[0]), []).append(name)
        d, reason = detect(
            board, gray, name, half_window_px=half_window_px, subpix_criteria=subpix_criteria
        )
        if d is None:
            missing[name] = reason
        else:
            dets.append(d)
    if len(sizes) > 1:
        desc = "; ".join(
            f"{w}x{h}: {', '.join(Path(n).name for n in ns[:4])}" for (w, h), ns in sizes.items()
        )
        raise ValueError(f"images of different sizes (one camera, one size): {desc}")
    if not dets:
        reasons = "; ".join(f"{Path(n).name}: {r}" for n, r in missing.items())
        raise ValueError(
            f"no board found in any of the {len(images)} images ({board.describe()}): {reasons}. "
            "Does the board file match the images?"
        )
    return dets, missing


# --------------------------------------------------------------------------- calibration
@dataclass
class ViewResult:
    detection: Detection
    rms_px: float
    T_cam_board: np.ndarray
    residuals_px: np.ndarray  # (N, 2) detected - projected


@dataclass
class IntrinsicsResult:
    """One camera's intrinsics with uncertainties and the views they come from."""

    camera: str
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    std: dict[str, float]
    model: str
    flags: int
    board: Board
    views: list[ViewResult]
    rejected: list[dict] = field(default_factory=list)  # {image, rms_px, reason}
    missing: dict[str, str] = field(default_factory=dict)  # image -> why no board
    date: str = field(default_factory=_now)

    def to_camera(self, T_cam_world: np.ndarray | None = None) -> Camera:
        def mean_std(*keys):  # the calibration's 1-sigma of the focal lengths / centre
            v = [self.std[k] for k in keys if k in self.std and np.isfinite(self.std[k])]
            return float(np.mean(v)) if v else None

        return Camera(
            self.camera,
            self.K,
            self.dist,
            np.eye(4) if T_cam_world is None else T_cam_world,
            self.image_size,
            self.rms_px,
            sigma_f_px=mean_std("fx", "fy"),
            sigma_c_px=mean_std("cx", "cy"),
        )

    @property
    def per_view_rms_px(self) -> dict[str, float]:
        return {v.detection.image: v.rms_px for v in self.views}

    def summary(self) -> str:
        s = self.std
        K = self.K
        lines = [
            f"camera {self.camera}: {len(self.views)} views, RMS {self.rms_px:.4f} px, model {self.model}",
            f"  fx = {K[0, 0]:.3f} +/- {s['fx']:.3f} px   fy = {K[1, 1]:.3f} +/- {s['fy']:.3f} px",
            f"  cx = {K[0, 2]:.3f} +/- {s['cx']:.3f} px   cy = {K[1, 2]:.3f} +/- {s['cy']:.3f} px",
            "  dist = ["
            + ", ".join(
                f"{v:.5f}+/-{s[n]:.5f}" for n, v in zip(STD_NAMES[4:], self.dist, strict=False)
            )
            + "]",
        ]
        for r in self.rejected:
            lines.append(f"  rejected {r['image']}: {r['reason']}")
        for im, why in self.missing.items():
            lines.append(f"  no board in {im}: {why}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "format": INTRINSICS_FORMAT,
            "camera": self.camera,
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "rms_px": float(self.rms_px),
            "std": {k: float(v) for k, v in self.std.items()},
            "model": self.model,
            "flags": int(self.flags),
            "board": self.board.to_dict(),
            "provenance": {"tool": "cathtrack", "date": self.date, "opencv": cv2.__version__},
            "rejected": self.rejected,
            "missing": self.missing,
            "views": [
                {
                    **v.detection.to_dict(),
                    "rms_px": float(v.rms_px),
                    "T_cam_board": v.T_cam_board.tolist(),
                    "residuals_px": np.round(v.residuals_px, 5).tolist(),
                }
                for v in self.views
            ],
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "<intrinsics>") -> IntrinsicsResult:
        if d.get("format") != INTRINSICS_FORMAT:
            raise ValueError(f"{source}: not a {INTRINSICS_FORMAT} file")
        views = [
            ViewResult(
                Detection.from_dict(v),
                float(v["rms_px"]),
                np.asarray(v["T_cam_board"], dtype=np.float64),
                np.asarray(v["residuals_px"], dtype=np.float64).reshape(-1, 2),
            )
            for v in d["views"]
        ]
        return cls(
            camera=d["camera"],
            image_size=tuple(d["image_size"]),
            K=np.asarray(d["K"], dtype=np.float64),
            dist=np.asarray(d["dist"], dtype=np.float64),
            rms_px=float(d["rms_px"]),
            std=dict(d["std"]),
            model=d["model"],
            flags=int(d["flags"]),
            board=Board.from_dict(d["board"], source),
            views=views,
            rejected=list(d.get("rejected") or []),
            missing=dict(d.get("missing") or {}),
            date=d.get("provenance", {}).get("date", ""),
        )

    def save(self, path: str | os.PathLike) -> None:
        atomic_write_text(path, yaml.dump(self.to_dict(), Dumper=_Dumper, sort_keys=False))

    @classmethod
    def load(cls, path: str | os.PathLike) -> IntrinsicsResult:
        path = Path(path)
        try:
            d = yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        except FileNotFoundError:
            raise FileNotFoundError(f"intrinsics file not found: {path}") from None
        return cls.from_dict(d, str(path))


class _Dumper(getattr(yaml, "CSafeDumper", yaml.SafeDumper)):  # type: ignore[misc]
    pass


def _flow_lists(dumper, data):
    # short numeric rows in flow style keeps the file readable (one corner / matrix row per line)
    flow = all(not isinstance(v, (list, dict)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _flow_lists)


def _pose(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return T


def _calibrate_once(dets, board, size, flags, K0):
    obj = [d.object_points(board).astype(np.float32) for d in dets]
    img = [d.corners_px.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, pve = cv2.calibrateCameraExtended(
        obj, img, size, K0.copy(), np.zeros(5), flags=flags, criteria=crit
    )
    views = []
    for d, o, r, t, e in zip(dets, obj, rvecs, tvecs, pve.ravel(), strict=False):
        proj, _ = cv2.projectPoints(o.astype(np.float64), r, t, K, dist)
        views.append(ViewResult(d, float(e), _pose(r, t), d.corners_px - proj.reshape(-1, 2)))
    std = {n: float(v) for n, v in zip(STD_NAMES, std_in.ravel()[: len(STD_NAMES)], strict=False)}
    if flags & cv2.CALIB_FIX_ASPECT_RATIO:
        # OpenCV estimates fy only and reports 0 for fx = aspect * fy
        std["fx"] = std["fy"] * K[0, 0] / K[1, 1]
    return float(rms), K, dist.ravel()[:5], std, views


def calibrate_intrinsics(
    detections: list[Detection],
    board: Board,
    camera: str = "camera",
    *,
    model: str = DEFAULT_MODEL,
    fix_aspect_ratio: bool = False,
    fix_principal_point: bool = False,
    reject_factor: float | None = 3.0,
    reject_min_px: float = 0.1,
    min_views: int = 5,
    missing: dict[str, str] | None = None,
) -> IntrinsicsResult:
    """Calibrate one camera from its detections (all of one image size).

    ``model`` is one of ``DISTORTION_MODELS``. ``reject_factor=None`` keeps every view.
    Raises ``ValueError`` when fewer than ``min_views`` usable views remain.
    """
    if model not in DISTORTION_MODELS:
        raise ValueError(
            f"unknown distortion model {model!r}; choose from {list(DISTORTION_MODELS)}"
        )
    missing = dict(missing or {})
    sizes = {tuple(d.image_size) for d in detections}
    if len(sizes) > 1:
        raise ValueError(
            f"camera {camera}: detections from images of different sizes {sorted(sizes)}"
        )
    if len(detections) < min_views:
        lost = "; ".join(f"{Path(k).name}: {v}" for k, v in missing.items())
        raise ValueError(
            f"camera {camera}: too few usable views: {len(detections)} with the board "
            f"(need >= {min_views})" + (f"; without a board: {lost}" if lost else "")
        )
    size = sizes.pop()
    flags = DISTORTION_MODELS[model] | _ALWAYS_FIXED
    K0 = np.eye(3)
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO  # fx/fy from K0 (1.0), as OpenCV's sample does
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
        K0 = np.array([[1.0, 0, (size[0] - 1) / 2], [0, 1.0, (size[1] - 1) / 2], [0, 0, 1]])
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        K0[0, 0] = K0[1, 1] = max(size)  # a rough focal guess is needed with USE_INTRINSIC_GUESS
    dets = list(detections)
    rejected: list[dict] = []
    while True:
        rms, K, dist, std, views = _calibrate_once(dets, board, size, flags, K0)
        if reject_factor is None:
            break
        errs = np.array([v.rms_px for v in views])
        med = float(np.median(errs))
        worst = int(np.argmax(errs))
        limit = max(reject_factor * med, med + reject_min_px)
        if errs[worst] <= limit:
            break
        if len(dets) - 1 < min_views:
            break  # keep it rather than fall below the minimum; the report flags it
        rejected.append(
            {
                "image": dets[worst].image,
                "rms_px": float(errs[worst]),
                "reason": (
                    f"view RMS {errs[worst]:.3f} px is {errs[worst] / med:.1f}x the median "
                    f"{med:.3f} px (limit {limit:.3f} px = max({reject_factor:g} x median, "
                    f"median + {reject_min_px:g} px))"
                ),
            }
        )
        dets.pop(worst)
    return IntrinsicsResult(
        camera=camera,
        image_size=size,
        K=K,
        dist=dist,
        rms_px=rms,
        std=std,
        model=model,
        flags=flags,
        board=board,
        views=views,
        rejected=rejected,
        missing=missing,
    )


def calibrate_images(
    images: list,
    board: Board,
    camera: str = "camera",
    *,
    names: list[str] | None = None,
    half_window_px: int | None = None,
    subpix_criteria=SUBPIX_CRITERIA,
    **kwargs,
) -> IntrinsicsResult:
    """Detect and calibrate in one call (images: paths or arrays)."""
    dets, missing = detect_images(
        board, images, names=names, half_window_px=half_window_px, subpix_criteria=subpix_criteria
    )
    return calibrate_intrinsics(dets, board, camera, missing=missing, **kwargs)
