"""Rendering a moving catheter under imaging conditions, and writing it as a recording.

:func:`imaging_sequence` is the moving catheter of ``cathtrack validate imaging``: a bend sweep
whose plane turns, with its shape known at any time (so the exposure can be sampled for motion
blur). :class:`ImagingRenderer` composes the conditions of :mod:`pipeline.simulate.imaging` on
the project's camera renderer (:mod:`pipeline.simulate.render`: its backdrop, its exact
silhouettes and its shading are used as they are); :func:`write_imaging_recording` writes the
frames with the project's recording writer, with the truth (truth.npz, truth masks) as
``cathtrack simulate`` does, plus ``truth/rig_true.yaml`` (the rig the images came from; the
recording's rig is the one to track with, perturbed under :class:`CalibrationError`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from calibration import Camera, Rig
from pipeline.simulate import imaging as im
from pipeline.simulate.render import (
    Cylinders,
    RenderConfig,
    Renderer,
    _disc_polygons,
    _shade,
    _silhouette,
    _stable_seed,
)
from pipeline.simulate.scenarios import (
    DEFAULT_RIG,
    PLANE_TILT_DEG,
    Scene,
    _geometric_scene,
    _plain,
    check_in_view,
    planar_shape_world,
    set_scene_truth,
)
from pipeline.types import Catheter

# The sweep: the body's bend grows from 20 to 120 deg (70 - 50 cos(pi t / 4 s)) while its plane
# turns from 20 to 50 deg off the vertical, over 4 s; the tip moves at up to ~20 mm/s.
SWEEP_DURATION_S = 4.0


def _bend_deg(t_s):
    return 70.0 - 50.0 * np.cos(np.pi * np.asarray(t_s) / 4.0)


def _azimuth_deg(t_s):
    return PLANE_TILT_DEG + 30.0 * np.asarray(t_s) / SWEEP_DURATION_S


@dataclass(frozen=True)
class ImagingSequence:
    """A scene (its frames and truth) and its shape at any time ``t_s`` (s from frame 0)."""

    scene: Scene
    times_s: np.ndarray

    def shape_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(centerline (M, 3), unit tangents (M, 3)) in the world at time ``t_s``."""
        cat = self.scene.catheter
        lb = cat.body_length_m
        k = math.radians(float(_bend_deg(t_s))) / lb
        az = math.radians(float(_azimuth_deg(t_s)))
        pts, tang, _ = planar_shape_world(
            self.scene.T_world_base, self.scene.s_m, np.array([0.0, lb]), np.array([k]), az
        )
        return pts, tang

    @property
    def duration_s(self) -> float:
        return SWEEP_DURATION_S


def imaging_sequence(frames: int = 40, catheter: Catheter | None = None) -> ImagingSequence:
    """``frames`` frames evenly over the 4 s sweep (10 Hz at 40 frames); exact known-curvature
    shapes (scenarios.py's A2 geometry with a turning plane)."""
    from pipeline.simulate.scenarios import DEFAULT_T_WORLD_BASE, _default_catheter

    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    cat = catheter or _default_catheter()
    n = int(frames)
    rate = n / SWEEP_DURATION_S
    t = np.arange(n) / rate
    lb = cat.body_length_m
    shapes = [
        (np.array([0.0, lb]), np.array([math.radians(b) / lb]), math.radians(a))
        for b, a in zip(_bend_deg(t), _azimuth_deg(t), strict=True)
    ]
    scene = _geometric_scene(
        "imaging-sweep",
        "issue-13",
        cat,
        DEFAULT_T_WORLD_BASE,
        rate,
        shapes,
        {"bend_deg": "70 - 50 cos(pi t / 4 s)", "azimuth_deg": "20 + 30 t / 4 s"},
    )
    return ImagingSequence(scene, t)


# ----------------------------------------------------------------------------------------------
# composition


@dataclass
class _Layer:
    """A thing drawn over the scene in one camera: its box, coverage and shaded radiance
    (both blurred by the optics), or for a translucent body its attenuation."""

    roi: tuple[int, int, int, int]
    cover: np.ndarray
    shade: np.ndarray
    translucent: bool = False


def _union(boxes):
    boxes = [b for b in boxes if b is not None and b[2] > b[0] and b[3] > b[1]]
    if not boxes:
        return None
    a = np.array(boxes)
    return int(a[:, 0].min()), int(a[:, 1].min()), int(a[:, 2].max()), int(a[:, 3].max())


def _blur(a: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(a, (0, 0), sigma) if sigma > 0 else a


def _rel(outer, inner):
    x0, y0 = inner[0] - outer[0], inner[1] - outer[1]
    return slice(y0, y0 + inner[3] - inner[1]), slice(x0, x0 + inner[2] - inner[0])


_BACKDROPS: dict[tuple, np.ndarray] = {}


class ImagingRenderer:
    """Renders an :class:`ImagingSequence`'s frames under a list of conditions.

    ``rig`` is the true rig (default: the BigMag synthetic rig, or :class:`im.OtherRig`'s);
    ``recording_rig`` is what the recording claims (perturbed under
    :class:`im.CalibrationError`). ``frame(i)`` returns the stored images, the truth masks (the
    catheter's own silhouettes at the frame's time, through the true rig) and per-camera
    visible fractions of the catheter (occluders).
    """

    def __init__(
        self,
        sequence: ImagingSequence,
        conditions=(),
        *,
        rig: Rig | None = None,
        render_config: RenderConfig | None = None,
        seed: int = 0,
    ):
        self.seq = sequence
        self.conditions = im.check_conditions(conditions)
        c = self.conditions
        self.seed = int(seed)
        other = im.first(c, im.OtherRig)
        self.rig = other.rig() if other is not None else (rig or Rig.load(DEFAULT_RIG))
        calib = im.first(c, im.CalibrationError)
        self.recording_rig = (
            self.rig
            if calib is None
            else calib.perturb(self.rig, np.random.default_rng(_stable_seed("calib", calib.seed)))
        )
        self.sensor = im.first(c, im.EmvaCamera)
        color = self.sensor is not None and self.sensor.bayer is not None
        # the sensor stage makes the noise: the render itself is noise-free
        base = render_config or RenderConfig()
        self.config = replace(base, color=color, noise_read_dn=0.0, noise_shot_gain=0.0)
        self.renderer = Renderer(self.rig, sequence.scene.catheter, self.config, seed=seed)
        self.cameras = self.rig.names
        self.blur = im.first(c, im.MotionBlur)
        self.shadow = im.first(c, im.Shadow)
        self.flicker = im.first(c, im.Flicker)
        self.jpeg = im.first(c, im.Jpeg)
        self.tool = im.first(c, im.Tool)
        self.coil = im.first(c, im.CoilEdge)
        self.sheath = im.first(c, im.Sheath)
        self.material = im.first(c, im.LightMaterial)
        self.noisy_background = im.first(c, im.NoisyBackground)
        if self.noisy_background is not None and self.sensor is None:
            raise ValueError("NoisyBackground: a noisy background needs an EmvaCamera condition")
        self.low_contrast = im.first(c, im.LowContrast)
        if self.low_contrast and self.low_contrast.noise_dn is None and self.sensor is None:
            raise ValueError(
                "LowContrast: its CNR needs the sensor's noise: add an EmvaCamera condition "
                "or give noise_dn"
            )
        illum = im.first(c, im.Illumination)
        self._cam: dict[str, dict] = {}
        for name in self.cameras:
            cam = self.rig.cameras[name]
            W, H = cam.image_size
            st: dict = {"bg": self._backdrop(name)}
            st["illum"] = None if illum is None else illum.field(W, H)
            st["coil"] = None if self.coil is None else self.coil.cover(cam)
            st["sheath"] = None if self.sheath is None else self._sheath_layer(cam)
            st["shade_cfg"] = self._shade_config(st["bg"])
            self._cam[name] = st

    def _backdrop(self, name: str) -> np.ndarray:
        """The renderer's backdrop of camera ``name``, shared by renderers of the same camera,
        config and seed (the protocol renders one per condition; each costs ~0.4 s)."""
        cam = self.rig.cameras[name]
        key = (
            name,
            cam.K.tobytes(),
            cam.T_cam_world.tobytes(),
            cam.image_size,
            self.config,
            self.seed,
        )
        if key not in _BACKDROPS:
            if len(_BACKDROPS) >= 8:
                _BACKDROPS.pop(next(iter(_BACKDROPS)))
            _BACKDROPS[key] = self.renderer._background_f32(name)
            _BACKDROPS[key].setflags(write=False)
        self.renderer._bg[name] = _BACKDROPS[key]
        return _BACKDROPS[key]

    # -- appearance of the catheter
    def _shade_config(self, bg: np.ndarray) -> RenderConfig:
        cfg = self.config
        if self.low_contrast is not None:
            level = float(bg.mean())
            lc = self.low_contrast
            noise = lc.noise_dn if lc.noise_dn is not None else self.sensor.sigma_radiance(level)
            a_body, a_mag = lc.attenuations(level, noise)
            # ambient 0, no specular: _shade then gives albedo * sqrt(1 - t^2), the chord
            return replace(cfg, body_albedo=a_body, magnet_albedo=a_mag, ambient=0.0, specular=0.0)
        if self.material is not None:
            body, mag = self.material.albedos()
            return replace(
                cfg,
                body_albedo=body,
                magnet_albedo=mag,
                ambient=self.material.ambient,
                specular=0.0,
            )
        return cfg

    def _shaded_layer(self, cam: Camera, cyl: Cylinders, cfg: RenderConfig, translucent=False):
        sil = _silhouette(cam, cyl, cfg.n_circle)
        if sil.roi[2] <= sil.roi[0]:
            return None, sil
        shade, cover = _shade(sil, cfg)
        s = cfg.blur_sigma_px
        return _Layer(sil.roi, _blur(cover, s), _blur(shade, s), translucent), sil

    def _sheath_layer(self, cam: Camera):
        sh = self.sheath
        T = self.seq.scene.T_world_base
        e, base = T[:3, 2], T[:3, 3]
        cyl = Cylinders(
            (base - sh.behind_m * e)[None],
            e[None],
            np.array([sh.behind_m + sh.into_view_m]),
            np.array([sh.radius_m]),
            np.zeros(1, bool),
        )
        cfg = replace(self.config, body_albedo=sh.albedo, specular=10.0)
        return self._shaded_layer(cam, cyl, cfg)[0]

    def _tool_cylinders(self, t_s: float) -> Cylinders:
        tl = self.tool
        x = tl.x_from_m + (tl.x_to_m - tl.x_from_m) * t_s / self.seq.duration_s
        return Cylinders(
            np.array([[x, tl.y_from_m, tl.height_m]]),
            np.array([[0.0, 1.0, 0.0]]),
            np.array([tl.y_to_m - tl.y_from_m]),
            np.array([tl.radius_m]),
            np.zeros(1, bool),
        )

    def _shadow_layer(self, cam: Camera, cyl: Cylinders):
        """Penumbra fraction (float32 box) of the catheter's shadow on the backdrop."""
        sh = self.shadow
        W, H = cam.image_size
        pts = _disc_polygons(cyl, 24)  # (K, 48, 3): the solid is their convex hulls' union
        n, d = sh.backdrop_plane(cam, self.seq.scene.T_world_base[:3, 3])
        uvs = []
        for L in sh.lamp_points_world(cam):
            v = pts - L
            lam = (d - n @ L) / (v @ n)  # central projection from the lamp onto the plane
            uvs.append(
                cam.project((L + lam[..., None] * v).reshape(-1, 3)).reshape((*pts.shape[:2], 2))
            )
        uv = np.stack(uvs)
        if not np.all(np.isfinite(uv)):
            return None
        m = 4 + int(3 * self.config.blur_sigma_px)
        lo = np.floor(uv.reshape(-1, 2).min(axis=0)).astype(int) - m
        hi = np.ceil(uv.reshape(-1, 2).max(axis=0)).astype(int) + m + 1
        x0, y0, x1, y1 = max(lo[0], 0), max(lo[1], 0), min(hi[0], W), min(hi[1], H)
        if x1 <= x0 or y1 <= y0:
            return None
        frac = np.zeros((y1 - y0, x1 - x0), np.float32)
        label = np.zeros_like(frac, dtype=np.uint8)
        for u in uv:
            label[:] = 0
            local = np.clip(np.round((u - np.array([x0, y0])) * 256.0), -(2**28), 2**28)
            for poly in local.astype(np.int32):
                cv2.fillConvexPoly(label, cv2.convexHull(poly), 1, cv2.LINE_8, 8)
            frac += label
        frac /= len(uv)
        return (int(x0), int(y0), int(x1), int(y1)), _blur(frac, self.config.blur_sigma_px)

    # -- one camera image
    def _apply(self, sub: np.ndarray, box, layer: _Layer | None, tint) -> None:
        if layer is None:
            return
        ys, xs = _rel(box, layer.roi)
        region = sub[ys, xs]
        cover, shade = layer.cover, layer.shade
        if region.ndim == 3:
            cover, shade = cover[:, :, None], shade[:, :, None]
        if layer.translucent:
            region *= 1.0 - shade  # shade is the attenuation a sqrt(1 - t^2)
        else:
            region *= 1.0 - cover
            region += shade * tint
        sub[ys, xs] = region

    def radiance(self, name: str, t_s: float, frame_gain: float = 1.0):
        """Scene radiance (float32, grey levels) of camera ``name`` at ``t_s``, with the truth
        mask (mid-exposure) and the visible fraction of the catheter."""
        cam = self.rig.cameras[name]
        st = self._cam[name]
        bg = st["bg"]
        tint = self.renderer._tint if bg.ndim == 3 else self.renderer._tint[0]
        times = self.blur.times(t_s) if self.blur is not None else np.array([t_s])
        samples = []
        truth_mask = None
        for tk in times:
            cl, tg = self.seq.shape_at(float(tk))
            cyl = self.renderer.cylinders(cl, s_m=self.seq.scene.s_m, tangents_world=tg)
            layer, sil = self._shaded_layer(
                cam, cyl, st["shade_cfg"], translucent=self.low_contrast is not None
            )
            shadow = None if self.shadow is None else self._shadow_layer(cam, cyl)
            tool = None
            if self.tool is not None:
                tool = self._shaded_layer(
                    cam,
                    self._tool_cylinders(float(tk)),
                    replace(self.config, body_albedo=self.tool.albedo),
                )[0]
            samples.append((layer, shadow, tool))
            if len(times) == 1:
                truth_mask = sil.mask
        if truth_mask is None:
            cl, tg = self.seq.shape_at(t_s)
            cyl = self.renderer.cylinders(cl, s_m=self.seq.scene.s_m, tangents_world=tg)
            truth_mask = _silhouette(cam, cyl, self.config.n_circle).mask
        boxes = []
        for layer, shadow, tool in samples:
            boxes += [None if layer is None else layer.roi, None if shadow is None else shadow[0]]
            boxes += [None if tool is None else tool.roi]
        if st["sheath"] is not None:
            boxes.append(st["sheath"].roi)
        box = _union(boxes)
        img = self._static(name, bg.copy())
        occl = np.zeros(bg.shape[:2], np.float32)  # what hides the catheter (for visibility)
        if box is not None:
            x0, y0, x1, y1 = box
            acc = np.zeros_like(bg[y0:y1, x0:x1])
            for layer, shadow, tool in samples:
                sub = bg[y0:y1, x0:x1].copy()
                if shadow is not None:
                    ys, xs = _rel(box, shadow[0])
                    f = 1.0 - self.shadow.strength * shadow[1]
                    sub[ys, xs] *= f[:, :, None] if sub.ndim == 3 else f
                self._apply(sub, box, layer, tint)
                self._apply(sub, box, tool, tint)
                self._apply(sub, box, st["sheath"], tint)
                acc += sub
            img[y0:y1, x0:x1] = acc / len(samples)
            mid_tool = samples[len(samples) // 2][2]
            if mid_tool is not None:
                ys, xs = _rel((0, 0), mid_tool.roi)
                occl[ys, xs] = np.maximum(occl[ys, xs], mid_tool.cover)
            if st["sheath"] is not None:
                ys, xs = _rel((0, 0), st["sheath"].roi)
                occl[ys, xs] = np.maximum(occl[ys, xs], st["sheath"].cover)
        img = self._coil_and_light(name, img, frame_gain)
        if st["coil"] is not None:
            occl = np.maximum(occl, st["coil"])
        n_true = int(truth_mask.sum())
        visible = 1.0 if n_true == 0 else float((occl[truth_mask] < 0.5).sum() / n_true)
        return img, truth_mask, visible

    def _static(self, name: str, img: np.ndarray) -> np.ndarray:
        """The static occluders over the backdrop (what background images hold too)."""
        sheath = self._cam[name]["sheath"]
        if sheath is not None:
            tint = self.renderer._tint if img.ndim == 3 else self.renderer._tint[0]
            self._apply(img, (0, 0), sheath, tint)
        return img

    def _coil_and_light(self, name: str, img: np.ndarray, gain: float) -> np.ndarray:
        st = self._cam[name]
        if st["coil"] is not None:
            c = st["coil"] if img.ndim == 2 else st["coil"][:, :, None]
            img = img * (1 - c) + self.coil.albedo * c
        if st["illum"] is not None:
            img = img * (st["illum"] if img.ndim == 2 else st["illum"][:, :, None])
        return img * gain if gain != 1.0 else img

    def _capture(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        img = ideal_or(self.sensor, radiance, rng)
        return self.jpeg.apply(img) if self.jpeg is not None else img

    def background(self, name: str) -> np.ndarray | None:
        """The stored background image (the sensor's mean over many frames), or None under
        :class:`im.NoBackground`."""
        if im.first(self.conditions, im.NoBackground) is not None:
            return None
        r = self._coil_and_light(name, self._static(name, self._cam[name]["bg"].copy()), 1.0)
        if self.sensor is None:
            return im.ideal_capture(r)
        if self.noisy_background is None:
            return self.sensor.mean_image(r)
        n = self.noisy_background.frames
        shots = [
            self.sensor.capture(r, np.random.default_rng(_stable_seed("bg", self.seed, name, k)))
            for k in range(n)
        ]
        if n == 1:
            return shots[0]
        mean = np.mean(np.stack(shots).astype(np.float64), axis=0)
        return np.rint(mean).astype(shots[0].dtype)  # an average stored at the camera's depth

    def frame(self, i: int) -> tuple[dict, dict, dict]:
        """(images, truth masks, visible fractions) by camera for frame position ``i``."""
        t = float(self.seq.times_s[i])
        gain = 1.0
        if self.flicker is not None:
            rng_f = np.random.default_rng(_stable_seed("flicker", self.seed, i))
            gain = self.flicker.gain(rng_f)
        images, masks, visible = {}, {}, {}
        for name in self.cameras:
            r, masks[name], visible[name] = self.radiance(name, t, gain)
            rng = np.random.default_rng(_stable_seed("sensor", self.seed, i, name))
            images[name] = self._capture(r, rng)
        return images, masks, visible


def ideal_or(sensor, radiance, rng):
    """The sensor's exposure of the radiance, or the ideal sensor's without one."""
    return im.ideal_capture(radiance) if sensor is None else sensor.capture(radiance, rng)


# ----------------------------------------------------------------------------------------------
# writing


def write_imaging_recording(
    out,
    sequence: ImagingSequence,
    conditions=(),
    *,
    seed: int = 0,
    rig: Rig | None = None,
    render_config: RenderConfig | None = None,
    overwrite: bool = False,
    name: str | None = None,
) -> dict:
    """Render ``sequence`` under ``conditions`` and write the recording folder ``out``.

    Returns what was written: frames, seconds, the visible fractions (F, cameras) and the
    conditions' descriptions (also in recording.yaml's ``simulation.imaging``).
    """
    from pipeline.recording.folder import RecordingWriter, write_mask_png

    t0 = time.perf_counter()
    r = ImagingRenderer(sequence, conditions, rig=rig, render_config=render_config, seed=seed)
    scene = sequence.scene
    check_in_view(scene, r.rig)
    desc = im.describe(r.conditions)
    meta = {
        "simulation": {
            "scenario": scene.name,
            "protocol": scene.protocol,
            "seed": int(seed),
            "parameters": _plain(scene.params),
            "render": _plain(r.config.__dict__),
            "imaging": _plain(desc),
            "truth_centerline_nodes": int(scene.s_m.size),
            "true_rig": "truth/rig_true.yaml",
        }
    }
    writer = RecordingWriter(
        out,
        rig=r.recording_rig,
        catheter=scene.catheter,
        frame_rate_hz=scene.frame_rate_hz,
        T_world_base=scene.T_world_base,
        cameras=r.cameras,
        name=name or scene.name,
        source="synthetic",
        gravity_world=scene.gravity_world,
        meta=meta,
        overwrite=overwrite,
        png_compression=r.config.png_compression,
    )
    visible = np.ones((len(scene), len(r.cameras)))
    try:
        for cam in r.cameras:
            bg = r.background(cam)
            if bg is not None:
                writer.write_background(cam, bg)
        for i in range(len(scene)):
            images, masks, vis = r.frame(i)
            visible[i] = [vis[c] for c in r.cameras]
            f = int(scene.frame[i])
            writer.add_frame(f, int(scene.t_ns[i]), scene.field_cmd_world_T[i], images=images)
            for cam in r.cameras:
                write_mask_png(writer.mask_path(f, cam), masks[cam])
            writer.add_truth(
                f,
                scene.centerline_world[i],
                scene.centerline_world[i, -1],
                scene.field_acting_world_T[i],
            )
        set_scene_truth(writer, scene, r.config.max_segment_m, visible_fraction=visible)
        (writer.tmp / "truth").mkdir(exist_ok=True)
        r.rig.save(writer.tmp / "truth" / "rig_true.yaml")
        path = writer.close()
    except BaseException:
        writer.abort()
        raise
    return {
        "path": str(path),
        "frames": len(scene),
        "render_s": time.perf_counter() - t0,
        "visible_fraction": visible,
        "conditions": desc,
    }


def true_rig_of(recording_path) -> Rig | None:
    """The rig a synthetic recording's images came from (``truth/rig_true.yaml``), if any."""
    p = Path(recording_path) / "truth" / "rig_true.yaml"
    return Rig.load(p) if p.is_file() else None
