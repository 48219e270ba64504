"""Extrinsics: every camera of the rig posed in one workspace (``world``) frame.

Two procedures (intrinsics come from ``calibration.intrinsics`` and stay fixed):

(a) ``extrinsics_from_origin_board``: one board placed on a fixture at a known pose
    ``T_world_board`` (identity: the board frame *is* the world frame) and seen by every camera.
    Each camera's pose is ``T_cam_world = T_cam_board T_world_board^-1`` with ``T_cam_board``
    from ``cv2.solvePnP`` (IPPE for planar targets: T. Collins, A. Bartoli, "Infinitesimal
    plane-based pose estimation", IJCV 109, 2014; then Levenberg-Marquardt refinement).

(b) ``extrinsics_from_views``: many synchronised views of a board moved through the workspace,
    each seen by two or more cameras. Every pair of cameras with shared views gets
    ``cv2.stereoCalibrate`` (intrinsics fixed) for its relative pose and RMS; a spanning tree of
    those pairs from the reference camera initialises a bundle adjustment of all camera poses and
    board poses together (``scipy.optimize.least_squares`` on the reprojection errors of every
    corner in every camera, the same cost ``stereoCalibrate`` minimises for two cameras and
    OpenCV 5's ``calibrateMultiview`` for more). One reference view, in which the board lies at
    ``T_world_board``, anchors the rig in the world frame. (Bundle adjustment: B. Triggs et al.,
    "Bundle adjustment - a modern synthesis", Vision Algorithms 2000; the Jacobian is analytic,
    from ``projectPoints`` and ``composeRT``.)

Both return a ``RigCalibration``; its ``save`` writes the rig file (DESIGN.md format, with
provenance: board, dates, OpenCV version, per-view errors) and a ``.calib.json`` beside it
that holds the observations the report plots.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from calibration.boards import Board
from calibration.camera import Camera
from calibration.intrinsics import Detection, IntrinsicsResult, detect
from calibration.rig import Rig
from pipeline.io import atomic_write_text

MIN_PAIR_VIEWS = 3


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _pose(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return T


def _rt(T: np.ndarray) -> np.ndarray:
    r, _ = cv2.Rodrigues(T[:3, :3])
    return np.concatenate([r.ravel(), T[:3, 3]])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (deg) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _project(cam_K, cam_dist, T_cam_board, pts_board) -> np.ndarray:
    r, t = _rt(T_cam_board)[:3], T_cam_board[:3, 3]
    uv, _ = cv2.projectPoints(pts_board.reshape(-1, 1, 3), r, t, cam_K, cam_dist)
    return uv.reshape(-1, 2)


def solve_board_pose(
    intr: IntrinsicsResult | Camera, det: Detection, board: Board
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """``T_cam_board`` of one detection, its RMS (px), residuals (N, 2) and the 1-sigma
    uncertainty of (rotation vector (rad), translation (m)) from the Gauss-Newton covariance."""
    K, dist = intr.K, intr.dist
    obj = det.object_points(board)
    img = det.corners_px.reshape(-1, 1, 2)
    ok, r, t = cv2.solvePnP(obj.reshape(-1, 1, 3), img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError(f"{det.image}: solvePnP failed")
    r, t = cv2.solvePnPRefineLM(obj.reshape(-1, 1, 3), img, K, dist, r, t)
    uv, J = cv2.projectPoints(obj.reshape(-1, 1, 3), r, t, K, dist)
    res = det.corners_px - uv.reshape(-1, 2)
    rms = float(np.sqrt((res**2).sum(axis=1).mean()))
    J6 = J[:, :6]
    dof = max(1, res.size - 6)
    sigma2 = float((res**2).sum()) / dof
    try:
        cov = sigma2 * np.linalg.inv(J6.T @ J6)
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(6, np.nan)
    return _pose(r, t), rms, res, std


@dataclass
class RigCalibration:
    """A solved rig with everything the report and the provenance need."""

    rig: Rig
    method: str
    board: Board
    T_world_board: np.ndarray
    intrinsics: dict[str, IntrinsicsResult]
    # per camera: list of {image, view, rms_px, T_cam_board, ids, corners_px, residuals_px}
    observations: dict[str, list[dict]]
    board_poses_world: list[np.ndarray]
    reference_view: int | None = None
    pairs: list[dict] = field(default_factory=list)
    pose_std: dict[str, dict] = field(default_factory=dict)
    date: str = field(default_factory=_now)

    def extrinsic_rms_px(self) -> dict[str, float]:
        out = {}
        for cam, obs in self.observations.items():
            r = np.concatenate([np.asarray(o["residuals_px"]).reshape(-1, 2) for o in obs])
            out[cam] = float(np.sqrt((r**2).sum(axis=1).mean()))
        return out

    def provenance(self) -> dict:
        from pipeline import __version__

        return {
            "tool": "cathtrack",
            "version": __version__,
            "date": self.date,
            "opencv": cv2.__version__,
            "method": self.method,
            "board": self.board.to_dict(),
            "T_world_board": np.asarray(self.T_world_board).tolist(),
            "reference_view": self.reference_view,
            "intrinsics": {
                name: {
                    "date": r.date,
                    "board": r.board.to_dict(),
                    "model": r.model,
                    "n_views": len(r.views),
                    "rms_px": float(r.rms_px),
                    "std": {k: float(v) for k, v in r.std.items()},
                    "rejected": r.rejected,
                    "missing": r.missing,
                }
                for name, r in self.intrinsics.items()
            },
            "per_view_rms_px": {
                name: {Path(k).name: round(float(v), 5) for k, v in r.per_view_rms_px.items()}
                for name, r in self.intrinsics.items()
            },
            "extrinsic_rms_px": {k: round(v, 5) for k, v in self.extrinsic_rms_px().items()},
            "extrinsic_per_view_rms_px": {
                cam: {Path(o["image"]).name: round(float(o["rms_px"]), 5) for o in obs}
                for cam, obs in self.observations.items()
            },
            "pose_std": self.pose_std,
            "pairs": self.pairs,
        }

    def sidecar_path(self, rig_path: str | os.PathLike) -> Path:
        return sidecar_path(rig_path)

    def to_sidecar(self) -> dict:
        return {
            "format": "cathtrack-rig-calibration/1",
            "method": self.method,
            "board": self.board.to_dict(),
            "T_world_board": np.asarray(self.T_world_board).tolist(),
            "reference_view": self.reference_view,
            "board_poses_world": [np.asarray(T).tolist() for T in self.board_poses_world],
            "observations": self.observations,
            "pairs": self.pairs,
            "pose_std": self.pose_std,
            "intrinsics": {k: v.to_dict() for k, v in self.intrinsics.items()},
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the rig file (with provenance) and its ``.calib.json`` sidecar, atomically."""
        path = Path(path)
        self.rig.provenance = self.provenance()
        atomic_write_text(sidecar_path(path), json.dumps(self.to_sidecar(), default=_json_default))
        self.rig.save(path)
        return path


def sidecar_path(rig_path: str | os.PathLike) -> Path:
    rig_path = Path(rig_path)
    return rig_path.with_name(rig_path.stem + ".calib.json")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _obs(det: Detection, view: int | None, T_cam_board, rms, res) -> dict:
    return {
        "image": det.image,
        "view": view,
        "rms_px": float(rms),
        "T_cam_board": np.asarray(T_cam_board).tolist(),
        "ids": [int(i) for i in det.ids],
        "corners_px": np.round(det.corners_px, 4).tolist(),
        "residuals_px": np.round(res, 5).tolist(),
    }


def _check_size(intr: IntrinsicsResult, det: Detection) -> None:
    if tuple(det.image_size) != tuple(intr.image_size):
        raise ValueError(
            f"camera {intr.camera}: image {det.image} is {det.image_size[0]}x{det.image_size[1]} "
            f"but its intrinsics are for {intr.image_size[0]}x{intr.image_size[1]}"
        )


def extrinsics_from_origin_board(
    intrinsics: dict[str, IntrinsicsResult],
    detections: dict[str, Detection],
    board: Board,
    T_world_board: np.ndarray | None = None,
) -> RigCalibration:
    """Procedure (a): one board at ``T_world_board`` seen by every camera (solvePnP each)."""
    T_wb = np.eye(4) if T_world_board is None else np.asarray(T_world_board, dtype=np.float64)
    cams: dict[str, Camera] = {}
    obs: dict[str, list[dict]] = {}
    pose_std: dict[str, dict] = {}
    for name, intr in intrinsics.items():
        if name not in detections or detections[name] is None:
            raise ValueError(f"camera {name}: no detection of the origin board")
        det = detections[name]
        _check_size(intr, det)
        T_cb, rms, res, std = solve_board_pose(intr, det, board)
        cams[name] = intr.to_camera(T_cb @ _inv(T_wb))
        obs[name] = [_obs(det, 0, T_cb, rms, res)]
        pose_std[name] = {
            "rotation_deg": float(np.degrees(np.linalg.norm(std[:3]))),
            "translation_mm": float(1e3 * np.linalg.norm(std[3:])),
        }
    return RigCalibration(
        rig=Rig(_with_pose_sigmas(cams, pose_std)),
        method="origin-board (solvePnP per camera)",
        board=board,
        T_world_board=T_wb,
        intrinsics=intrinsics,
        observations=obs,
        board_poses_world=[T_wb],
        reference_view=0,
        pose_std=pose_std,
    )


def _common(a: Detection, b: Detection):
    ids, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    return ids, a.corners_px[ia], b.corners_px[ib]


def stereo_pair(
    ia: IntrinsicsResult, ib: IntrinsicsResult, da: list, db: list, board: Board
) -> dict | None:
    """``cv2.stereoCalibrate`` (intrinsics fixed) over the views both cameras saw.
    Returns ``{T_b_a, rms_px, n_views, baseline_m}`` or None with too few shared views."""
    obj, pa, pb, used = [], [], [], []
    for k, (a, b) in enumerate(zip(da, db, strict=False)):
        if a is None or b is None:
            continue
        ids, ca, cb = _common(a, b)
        if len(ids) < 6:
            continue
        obj.append(board.object_points(ids).astype(np.float32).reshape(-1, 1, 3))
        pa.append(ca.astype(np.float32).reshape(-1, 1, 2))
        pb.append(cb.astype(np.float32).reshape(-1, 1, 2))
        used.append(k)
    if len(used) < MIN_PAIR_VIEWS:
        return None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, *_, R, T, _E, _F, _rv, _tv, pve = cv2.stereoCalibrateExtended(
        obj,
        pa,
        pb,
        ia.K.copy(),
        ia.dist.copy(),
        ib.K.copy(),
        ib.dist.copy(),
        tuple(ia.image_size),
        np.eye(3),
        np.zeros((3, 1)),
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=crit,
    )
    T_ba = np.eye(4)
    T_ba[:3, :3] = R
    T_ba[:3, 3] = T.ravel()
    return {
        "T_b_a": T_ba,
        "rms_px": float(rms),
        "n_views": len(used),
        "views": used,
        "per_view_rms_px": np.asarray(pve).reshape(len(used), -1).tolist(),
        "baseline_m": float(np.linalg.norm(T)),
    }


def extrinsics_from_views(
    intrinsics: dict[str, IntrinsicsResult],
    views: dict[str, list[Detection | None]],
    board: Board,
    reference_view: int = 0,
    T_world_board: np.ndarray | None = None,
) -> RigCalibration:
    """Procedure (b): synchronised views (``views[camera][k]`` is the detection of view k or
    None) -> stereo pairs -> bundle adjustment -> anchored by ``reference_view``."""
    T_wb = np.eye(4) if T_world_board is None else np.asarray(T_world_board, dtype=np.float64)
    names = list(intrinsics)
    if len(names) < 2:
        raise ValueError("procedure (b) needs at least two cameras")
    n_views = {len(views.get(n, [])) for n in names}
    if len(n_views) != 1:
        raise ValueError(
            f"cameras hold different numbers of synchronised views: "
            f"{ {n: len(views.get(n, [])) for n in names} }"
        )
    nv = n_views.pop()
    if not 0 <= reference_view < nv:
        raise ValueError(f"reference view {reference_view} outside 0..{nv - 1}")
    for n in names:
        for d in views[n]:
            if d is not None:
                _check_size(intrinsics[n], d)
    # per-view PnP (initial board poses) in each camera
    pnp: dict[str, list] = {n: [None] * nv for n in names}
    for n in names:
        for k, d in enumerate(views[n]):
            if d is not None:
                pnp[n][k] = solve_board_pose(intrinsics[n], d, board)[0]
    ref_cams = [n for n in names if views[n][reference_view] is not None]
    if not ref_cams:
        raise ValueError(f"no camera sees the board in the reference view {reference_view}")
    ref = ref_cams[0]
    # stereo pairs, then a spanning tree (most shared views first) from the reference camera
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            p = stereo_pair(intrinsics[a], intrinsics[b], views[a], views[b], board)
            if p is not None:
                pairs.append({"a": a, "b": b, **p})
    T_cam_ref = {ref: np.eye(4)}
    while len(T_cam_ref) < len(names):
        best = None
        for p in pairs:
            if (p["a"] in T_cam_ref) != (p["b"] in T_cam_ref):
                if best is None or p["n_views"] > best["n_views"]:
                    best = p
        if best is None:
            lost = [n for n in names if n not in T_cam_ref]
            raise ValueError(
                f"cameras {lost} share fewer than {MIN_PAIR_VIEWS} board views with the others"
            )
        a, b = best["a"], best["b"]
        if a in T_cam_ref:
            T_cam_ref[b] = best["T_b_a"] @ T_cam_ref[a]
        else:
            T_cam_ref[a] = _inv(best["T_b_a"]) @ T_cam_ref[b]
    # initial board poses in the reference camera frame
    T_ref_board: list[np.ndarray | None] = [None] * nv
    for k in range(nv):
        for n in names:
            if pnp[n][k] is not None:
                T_ref_board[k] = _inv(T_cam_ref[n]) @ pnp[n][k]
                break
    T_cam_ref, T_ref_board, (x, cov, slices) = _bundle_adjust(
        intrinsics, views, board, ref, T_cam_ref, T_ref_board
    )
    pose_std = {n: _world_pose_std(x, cov, slices, n, reference_view, T_wb) for n in names}
    T_ref_world = T_ref_board[reference_view] @ _inv(T_wb)
    cams = {n: intrinsics[n].to_camera(T_cam_ref[n] @ T_ref_world) for n in names}
    T_world_ref = _inv(T_ref_world)
    obs: dict[str, list[dict]] = {n: [] for n in names}
    for n in names:
        for k, d in enumerate(views[n]):
            if d is None or T_ref_board[k] is None:
                continue
            T_cb = T_cam_ref[n] @ T_ref_board[k]
            uv = _project(intrinsics[n].K, intrinsics[n].dist, T_cb, d.object_points(board))
            res = d.corners_px - uv
            obs[n].append(_obs(d, k, T_cb, np.sqrt((res**2).sum(1).mean()), res))
    for p in pairs:
        T = p.pop("T_b_a")
        p["T_b_a"] = T.tolist()
    return RigCalibration(
        rig=Rig(_with_pose_sigmas(cams, pose_std)),
        method="synchronised views (stereoCalibrate pairs + bundle adjustment)",
        board=board,
        T_world_board=T_wb,
        intrinsics=intrinsics,
        observations=obs,
        board_poses_world=[T_world_ref @ T for T in T_ref_board if T is not None],
        reference_view=reference_view,
        pairs=pairs,
        pose_std=pose_std,
    )


def _bundle_adjust(intrinsics, views, board, ref, T_cam_ref, T_ref_board):
    """Joint least squares of camera poses (the reference camera fixed at identity) and board
    poses over every corner reprojection; intrinsics fixed."""
    names = [n for n in intrinsics if n != ref]
    vis = [k for k, T in enumerate(T_ref_board) if T is not None]
    x0 = np.concatenate([_rt(T_cam_ref[n]) for n in names] + [_rt(T_ref_board[k]) for k in vis])
    blocks = []  # (camera name, cam index or -1, view slot, object points, image points)
    for n in intrinsics:
        ci = -1 if n == ref else names.index(n)
        for slot, k in enumerate(vis):
            d = views[n][k]
            if d is not None:
                blocks.append((n, ci, slot, d.object_points(board), d.corners_px))
    nc = len(names)

    m = sum(2 * len(b[3]) for b in blocks)

    def _blocks(x, with_jac):
        for n, ci, slot, obj, img in blocks:
            rb, tb = (
                x[6 * (nc + slot) : 6 * (nc + slot) + 3],
                x[6 * (nc + slot) + 3 : 6 * (nc + slot) + 6],
            )
            if ci < 0:
                r, t = rb, tb
                dr = None
            else:
                rc, tc = x[6 * ci : 6 * ci + 3], x[6 * ci + 3 : 6 * ci + 6]
                # (r, t) = camera o board; composeRT also gives the chain-rule derivatives
                r, t, *dr = cv2.composeRT(rb, tb, rc, tc)
            uv, J = cv2.projectPoints(
                obj.reshape(-1, 1, 3), r, t, intrinsics[n].K, intrinsics[n].dist
            )
            yield (
                n,
                ci,
                slot,
                (uv.reshape(-1, 2) - img).ravel(),
                (J[:, :6], dr) if with_jac else None,
            )

    def fun(x):
        return np.concatenate([res for *_, res, _ in _blocks(x, False)])

    def jac(x):
        # analytic Jacobian: d(pixels)/d(composed pose) from projectPoints, times
        # d(composed pose)/d(board pose, camera pose) from composeRT
        J = lil_matrix((m, x.size))
        row = 0
        for _n, ci, slot, res, (Jp, dr) in _blocks(x, True):
            rows = slice(row, row + res.size)
            Jr, Jt = Jp[:, :3], Jp[:, 3:]
            cb = slice(6 * (nc + slot), 6 * (nc + slot) + 6)
            if dr is None:
                J[rows, cb] = Jp
            else:
                dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = dr
                J[rows, cb] = np.hstack([Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1])
                J[rows, 6 * ci : 6 * ci + 6] = np.hstack(
                    [Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2]
                )
            row += res.size
        return J.tocsr()

    sol = least_squares(fun, x0, jac=jac, method="trf", x_scale="jac", xtol=1e-10, ftol=1e-10)
    x = sol.x
    T_cam = {ref: np.eye(4)}
    for i, n in enumerate(names):
        T_cam[n] = _pose(*np.split(x[6 * i : 6 * i + 6], 2))
    T_board: list[np.ndarray | None] = [None] * len(T_ref_board)
    for slot, k in enumerate(vis):
        T_board[k] = _pose(*np.split(x[6 * (nc + slot) : 6 * (nc + slot) + 6], 2))
    return T_cam, T_board, _pose_covariance(sol, names, vis)


def _pose_covariance(sol, names, vis):
    """Gauss-Newton covariance of the bundle adjustment's parameters, sigma^2 (J^T J)^-1, with
    sigma^2 the residual variance; and a map from (camera | view) to its parameter slice."""
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    dof = max(1, J.shape[0] - J.shape[1])
    sigma2 = 2.0 * float(sol.cost) / dof
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((J.shape[1], J.shape[1]), np.nan)
    nc = len(names)
    slices = {("cam", n): slice(6 * i, 6 * i + 6) for i, n in enumerate(names)}
    slices.update({("view", k): slice(6 * (nc + s), 6 * (nc + s) + 6) for s, k in enumerate(vis)})
    return sol.x.copy(), cov, slices


def _with_pose_sigmas(cams: dict[str, Camera], pose_std: dict[str, dict]) -> dict[str, Camera]:
    """The cameras with the pose's 1-sigma per axis in the rig file (Camera.sigma_rot_rad,
    sigma_t_m): the rotation's and the centre's norms over three axes, divided by sqrt 3 (a
    shift of the camera-frame translation moves the centre by as much)."""
    from dataclasses import replace

    out = {}
    for n, c in cams.items():
        ps = pose_std.get(n) or {}
        rot, tr = ps.get("rotation_deg"), ps.get("translation_mm")
        out[n] = replace(
            c,
            sigma_rot_rad=None if rot is None else float(np.radians(rot) / np.sqrt(3.0)),
            sigma_t_m=None if tr is None else float(tr * 1e-3 / np.sqrt(3.0)),
        )
    return out


def _world_pose_std(x, cov, slices, cam, reference_view, T_wb) -> dict:
    """1-sigma error of a camera's world pose (centre in mm, rotation in deg), propagated
    linearly (numerical derivative) from the bundle adjustment's covariance through
    T_cam_world = T_cam_ref T_ref_board(reference view) T_world_board^-1."""
    idx = [slices[("view", reference_view)]] + (
        [slices[("cam", cam)]] if ("cam", cam) in slices else []
    )
    cols = np.concatenate([np.arange(sl.start, sl.stop) for sl in idx])

    def f(xx):
        Tb = _pose(*np.split(xx[slices[("view", reference_view)]], 2))
        Tc = _pose(*np.split(xx[slices[("cam", cam)]], 2)) if ("cam", cam) in slices else np.eye(4)
        T = Tc @ Tb @ _inv(T_wb)
        return np.concatenate([_inv(T)[:3, 3], cv2.Rodrigues(T[:3, :3])[0].ravel()])

    f0 = f(x)
    G = np.zeros((6, len(cols)))
    for j, c in enumerate(cols):
        xx = x.copy()
        xx[c] += 1e-7
        G[:, j] = (f(xx) - f0) / 1e-7
    C = G @ cov[np.ix_(cols, cols)] @ G.T
    sd = np.sqrt(np.clip(np.diag(C), 0, None))
    return {
        "translation_mm": float(1e3 * np.linalg.norm(sd[:3])),
        "rotation_deg": float(np.degrees(np.linalg.norm(sd[3:]))),
    }


# ------------------------------------------------------------------------ image front end
def detect_synchronised(
    board: Board, images: dict[str, list], intrinsics: dict[str, IntrinsicsResult] | None = None
) -> tuple[dict[str, list[Detection | None]], dict[str, dict[str, str]]]:
    """Detect the board in synchronised image lists (``images[camera][k]``: paths or arrays).
    Returns the detections (None where the board was not found) and the reasons by camera."""
    lens = {n: len(v) for n, v in images.items()}
    if len(set(lens.values())) != 1:
        raise ValueError(f"synchronised image lists differ in length: {lens}")
    out: dict[str, list[Detection | None]] = {}
    why: dict[str, dict[str, str]] = {}
    for n, ims in images.items():
        out[n], why[n] = [], {}
        for k, im in enumerate(ims):
            name = str(im) if isinstance(im, (str, os.PathLike)) else f"{n}_view{k:03d}"
            d, reason = detect(board, im, name)
            if d is not None and intrinsics and n in intrinsics:
                _check_size(intrinsics[n], d)
            out[n].append(d)
            if d is None:
                why[n][name] = reason
        if all(d is None for d in out[n]):
            reasons = "; ".join(f"{Path(k).name}: {v}" for k, v in why[n].items())
            raise ValueError(
                f"camera {n}: no board found in any image ({board.describe()}): {reasons}"
            )
    return out, why
