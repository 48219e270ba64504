"""Check a rig on held-out views (images not used to calibrate it).

Two measures, both in the units a user can judge:

* reprojection: per camera, the board pose of each held-out view is solved with the rig's
  intrinsics (``solvePnP``) and the RMS of the corner residuals is reported (px). It tests
  the intrinsics (distortion, focal length) on new data.
* stereo: for every pair of cameras and every view both saw, the common corners are
  triangulated with the rig (extrinsics included; linear DLT on undistorted, normalised
  coordinates, Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., §12.2), reprojected into
  both cameras (px), and the distances between all pairs of triangulated corners are compared
  with the board's true distances (mm): the metric error the carving will see.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calibration.boards import Board
from calibration.camera import Camera
from calibration.extrinsics import detect_synchronised, solve_board_pose
from calibration.intrinsics import Detection
from calibration.rig import Rig
from pipeline.io import atomic_write_text


@dataclass
class CheckThresholds:
    """Pass/fail limits of a held-out check."""

    reprojection_rms_px: float = 0.5
    stereo_reprojection_rms_px: float = 0.5
    # half and two voxels of the default 0.5 mm carving grid
    distance_rms_mm: float = 0.25
    distance_max_mm: float = 1.0


@dataclass
class CheckResult:
    per_camera: dict[str, dict]  # camera -> {views: {image: rms_px}, rms_px}
    pairs: list[dict]  # {a, b, n_views, reprojection_rms_px, distance_err_mm: {...}}
    thresholds: CheckThresholds = field(default_factory=CheckThresholds)
    missing: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def failures(self) -> list[str]:
        th = self.thresholds
        out = []
        for cam, r in self.per_camera.items():
            if r["rms_px"] > th.reprojection_rms_px:
                out.append(
                    f"{cam}: held-out reprojection RMS {r['rms_px']:.3f} px > {th.reprojection_rms_px} px"
                )
        for p in self.pairs:
            name = f"{p['a']}-{p['b']}"
            if p["reprojection_rms_px"] > th.stereo_reprojection_rms_px:
                out.append(
                    f"{name}: triangulated reprojection RMS {p['reprojection_rms_px']:.3f} px > "
                    f"{th.stereo_reprojection_rms_px} px"
                )
            d = p["distance_err_mm"]
            if d["rms"] > th.distance_rms_mm:
                out.append(
                    f"{name}: distance error RMS {d['rms']:.3f} mm > {th.distance_rms_mm} mm"
                )
            if d["max"] > th.distance_max_mm:
                out.append(
                    f"{name}: distance error max {d['max']:.3f} mm > {th.distance_max_mm} mm"
                )
        return out

    @property
    def passed(self) -> bool:
        return not self.failures and bool(self.pairs or self.per_camera)

    def summary(self) -> str:
        lines = []
        for cam, r in self.per_camera.items():
            lines.append(
                f"{cam}: {len(r['views'])} held-out views, reprojection RMS {r['rms_px']:.4f} px"
            )
        for p in self.pairs:
            d = p["distance_err_mm"]
            lines.append(
                f"{p['a']}-{p['b']}: {p['n_views']} views, {d['n']} distances: error mean "
                f"{d['mean']:+.4f} mm, std {d['std']:.4f}, RMS {d['rms']:.4f}, max {d['max']:.4f} mm; "
                f"triangulated reprojection RMS {p['reprojection_rms_px']:.4f} px"
            )
        lines.append("PASS" if self.passed else "FAIL: " + "; ".join(self.failures))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "format": "cathtrack-rig-check/1",
            "per_camera": self.per_camera,
            "pairs": self.pairs,
            "thresholds": asdict(self.thresholds),
            "missing": self.missing,
            "passed": self.passed,
            "failures": self.failures,
        }

    def save(self, path: str | os.PathLike) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))


def triangulate(cam_a: Camera, cam_b: Camera, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """World points (N, 3) from pixel pairs (N, 2) of two cameras (linear DLT, undistorted)."""
    na = cv2.undistortPoints(uv_a.reshape(-1, 1, 2), cam_a.K, cam_a.dist).reshape(-1, 2)
    nb = cv2.undistortPoints(uv_b.reshape(-1, 1, 2), cam_b.K, cam_b.dist).reshape(-1, 2)
    X = cv2.triangulatePoints(cam_a.T_cam_world[:3], cam_b.T_cam_world[:3], na.T, nb.T)
    return (X[:3] / X[3]).T


def check_views(
    rig: Rig,
    board: Board,
    views: dict[str, list[Detection | None]],
    thresholds: CheckThresholds | None = None,
    missing: dict[str, dict[str, str]] | None = None,
) -> CheckResult:
    """Check ``rig`` on synchronised detections ``views[camera][k]`` (None where not seen)."""
    unknown = set(views) - set(rig.cameras)
    if unknown:
        raise ValueError(f"cameras {sorted(unknown)} are not in the rig ({rig.names})")
    per_camera = {}
    for name, dets in views.items():
        cam = rig.cameras[name]
        errs, res_all = {}, []
        for d in dets:
            if d is None:
                continue
            if tuple(d.image_size) != tuple(cam.image_size):
                raise ValueError(
                    f"camera {name}: image {d.image} is {d.image_size[0]}x{d.image_size[1]}, "
                    f"the rig's camera is {cam.image_size[0]}x{cam.image_size[1]}"
                )
            _T, rms, res, _ = solve_board_pose(cam, d, board)
            errs[Path(d.image).name] = float(rms)
            res_all.append(res)
        if res_all:
            r = np.concatenate(res_all)
            per_camera[name] = {"views": errs, "rms_px": float(np.sqrt((r**2).sum(1).mean()))}
    names = [n for n in views if n in rig.cameras]
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            errs_mm, reproj, n_views = [], [], 0
            for da, db in zip(views[a], views[b], strict=True):
                if da is None or db is None:
                    continue
                ids, ia, ib = np.intersect1d(da.ids, db.ids, return_indices=True)
                if len(ids) < 2:
                    continue
                n_views += 1
                X = triangulate(rig[a], rig[b], da.corners_px[ia], db.corners_px[ib])
                for cam, uv in ((rig[a], da.corners_px[ia]), (rig[b], db.corners_px[ib])):
                    reproj.append(cam.project(X) - uv)
                B = board.object_points(ids)
                iu, ju = np.triu_indices(len(ids), k=1)
                d_est = np.linalg.norm(X[iu] - X[ju], axis=1)
                d_true = np.linalg.norm(B[iu] - B[ju], axis=1)
                errs_mm.append(1e3 * (d_est - d_true))
            if not n_views:
                continue
            e = np.concatenate(errs_mm)
            r = np.concatenate(reproj)
            pairs.append(
                {
                    "a": a,
                    "b": b,
                    "n_views": n_views,
                    "reprojection_rms_px": float(np.sqrt((r**2).sum(1).mean())),
                    "distance_err_mm": {
                        "n": int(e.size),
                        "mean": float(e.mean()),
                        "std": float(e.std()),
                        "rms": float(np.sqrt((e**2).mean())),
                        "max": float(np.abs(e).max()),
                    },
                }
            )
    if not per_camera:
        raise ValueError("no held-out view holds the board")
    return CheckResult(per_camera, pairs, thresholds or CheckThresholds(), dict(missing or {}))


def check_images(
    rig: Rig, board: Board, images: dict[str, list], thresholds: CheckThresholds | None = None
) -> CheckResult:
    """Detect the board in synchronised held-out images and check the rig on them."""
    unknown = set(images) - set(rig.cameras)
    if unknown:
        raise ValueError(f"cameras {sorted(unknown)} are not in the rig ({rig.names})")
    views, why = detect_synchronised(board, images)
    return check_views(rig, board, views, thresholds, why)
