"""Typed configuration (pydantic), loaded from TOML; `cathtrack config` dumps the defaults.

One section per stage. Units are SI and named in the field names (``voxel_m``, ``*_m``).
The effective config is written into every run folder (config.toml) and the MCAP metadata.
TOML has no null: a key that is None (unset, e.g. no crop) is written ``key = "none"`` and read
back as None (a file literally named ``none`` is ``"./none"``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.carving import DEFAULT_RULE, Rule

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser from PyPI
    import tomli as tomllib


# TOML has no null: an unset key (None) is written as this string, so that it reloads as None
# and not as the key's default (a dropped ``workspace_lo_m = None`` came back as the default
# crop, and the run's fingerprint, a hash of this text, did not see it).
TOML_NONE = "none"


def _check_box(lo, hi, lo_key: str, hi_key: str) -> None:
    """``ValueError`` naming the keys, their values and the axes where ``lo >= hi``."""
    bad = [a for a, l_, h in zip("xyz", lo, hi, strict=True) if not l_ < h]
    if bad:
        raise ValueError(
            f"{lo_key} = {list(lo)} and {hi_key} = {list(hi)}: the box is empty or inverted "
            f"along {', '.join(bad)} ({lo_key.split()[-1]} must be below {hi_key} on every axis)"
        )


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @model_validator(mode="before")
    @classmethod
    def _none_from_toml(cls, data):
        """``key = "none"`` is None for the keys that may be None (the others refuse it).
        Keys spelt the British way (``refine_centreline``), as configs of cathtrack 0.1 have
        them, read as their ``centerline`` names."""
        if not isinstance(data, dict):
            return data
        data = {k.replace("centreline", "centerline"): v for k, v in data.items()}
        out = dict(data)
        for key, value in data.items():
            field = cls.model_fields.get(key)
            if value == TOML_NONE and field is not None and _allows_none(field.annotation):
                out[key] = None
        return out


def _allows_none(annotation) -> bool:
    return type(None) in get_args(annotation)


class SegmentationConfig(_Section):
    """Silhouettes from background difference (pipeline/segmentation.py)."""

    threshold: float = Field(
        25.0, description="grey-level difference that counts as catheter (threshold_mode fixed)"
    )
    threshold_mode: Literal["noise", "fixed", "otsu"] = Field(
        "noise",
        description="noise: hysteresis at k_strong / k_weak times each image's measured noise; "
        "fixed: `threshold`; otsu: Otsu on the difference image, never below `threshold`",
    )
    k_strong: float = Field(
        5.0, gt=0, description="seed threshold, in units of the measured noise (block means)"
    )
    k_weak: float = Field(
        2.5, gt=0, description="growth threshold (hysteresis), in units of the measured noise"
    )
    k_pixel: float = Field(
        4.0,
        gt=0,
        description="full-resolution threshold, in units of the (smoothed) pixel noise; the "
        "edge itself is at half the local contrast",
    )
    min_strong_dn: float = Field(
        5.0, ge=0, description="the seed threshold is never below this (DN; noise-free images)"
    )
    min_weak_dn: float = Field(
        2.5, ge=0, description="the growth threshold is never below this (DN)"
    )
    coarse_factor: int = Field(
        4,
        ge=1,
        description="detection on f x f block means (noise f times lower), then full "
        "resolution in the box found",
    )
    stats_band_step: int = Field(
        8, ge=1, description="gain, offset and noise from every this-many-th row of blocks"
    )
    fit_gain_offset: bool = Field(
        True, description="fit image = a background + b per frame (flicker, auto-exposure)"
    )
    max_gain_change: float = Field(
        1.5, gt=1, description="a fitted gain beyond [1/x, x] is not applied (another scene)"
    )
    max_offset_dn: float = Field(
        40.0, ge=0, description="a fitted offset beyond this (DN) is not applied"
    )
    edge_snr: float = Field(
        10.0, gt=0, description="smooth the difference until contrast / noise reaches this"
    )
    max_edge_sigma_px: float = Field(
        4.0, ge=0, description="the most smoothing (Gaussian sigma, px) of the difference"
    )
    shadow_radius_tubes: float = Field(
        1.2,
        ge=0,
        description="with a tube prior, the edge is at half the contrast within "
        "this many tube widths (a shadow beside the body falls below it)",
    )
    tube_close_fraction: float = Field(
        0.5,
        ge=0,
        description="with a tube prior, fill concavities narrower than this many tube widths "
        "(x2) where the smoothed difference is above the noise (0 = off)",
    )
    min_contrast_of_main: float = Field(
        0.5,
        ge=0,
        le=1,
        description="keep another component only if its mean contrast is at "
        "least this share of the body's (a detached shadow is fainter)",
    )
    translucent_cnr: float = Field(
        5.0,
        ge=0,
        description="with a tube prior, a body whose contrast-to-noise per pixel is below this "
        "is taken as a translucent tube (contrast ~ its chord, fading to 0 at the rim): edges "
        "at translucent_edge_fraction of the peak within a tube width (0 = off)",
    )
    translucent_edge_fraction: float = Field(
        0.2,
        gt=0,
        lt=0.5,
        description="a translucent tube's first cut, at this share of the peak difference "
        "within a tube width, gives the local radius whose blurred chord sets the edge",
    )
    translucent_edge_sigma_px: float = Field(
        2.0,
        ge=0,
        description="a translucent tube's difference is smoothed by at least this Gaussian "
        "sigma (px): its rim lies at ~2 sigma of the smoothed noise",
    )
    translucent_k_pixel: float = Field(
        3.0,
        gt=0,
        description="a translucent tube's full-resolution threshold, in units of the smoothed "
        "pixel noise (k_pixel for other bodies)",
    )
    blur_px: int = Field(
        0, ge=0, description="Gaussian blur kernel (odd px, 0 = off) before the threshold"
    )
    half_max_px: int = Field(
        6,
        ge=0,
        description="edge at half the largest difference within this radius (0 = plain threshold)",
    )
    open_px: int = 1
    close_px: int = 3
    min_area_px: int = 200
    min_fraction_of_largest: float = Field(
        0.02,
        ge=0,
        le=1,
        description="keep a component if its area is at least this share of the largest",
    )
    max_components: int = Field(4, ge=1, description="at most this many components per camera")
    fill_holes_px: int = Field(
        6000,
        ge=0,
        description="fill holes up to this area (specular highlights: the magnet's, seen "
        "along its axis, reaches ~3600 px at BigMag's scale; a curled body's loop is larger)",
    )
    roi_margin_px: int = Field(
        8, ge=0, description="full resolution runs only in the foreground box plus this margin"
    )
    fallback: Literal["error", "otsu_dark", "otsu_bright"] = Field(
        "error",
        description="no background for a camera: raise, or Otsu on the image (dark/bright catheter)",
    )
    background_frames: int = Field(
        15, ge=1, description="frames for a learnt background (median, repaired, tested)"
    )
    max_static_fraction: float = Field(
        0.5,
        gt=0,
        le=1,
        description="a learnt background is refused if the catheter did not move over more "
        "than this share of its length (inpainted from the backdrop around it)",
    )
    max_noise_dn: float = Field(
        20.0,
        gt=0,
        description="the measured noise is capped here (DN): a frame unlike its background "
        "over half of it is not noise",
    )
    max_foreground_fraction: float = Field(
        0.2,
        gt=0,
        le=1,
        description="a silhouette covering more of the image is an error (lights off, lens cap, "
        "wrong background): the frame is dropped",
    )


class CarvingConfig(_Section):
    """Voxel carving of the workspace box (pipeline/carving.py)."""

    lo_m: tuple[float, float, float] = (-0.015, -0.04, -0.04)
    hi_m: tuple[float, float, float] = (0.06, 0.04, 0.04)
    voxel_m: float = Field(0.0005, gt=0)
    rule: Rule = Field(
        DEFAULT_RULE, description="keep a voxel whose centre (or padded footprint) is in every mask"
    )
    outside: Literal["carve", "keep"] = "carve"
    threads: int = Field(0, ge=0, description="0 = all cores")

    @model_validator(mode="after")
    def _box_not_inverted(self):
        # an inverted box would fail every frame's carving: refused here, naming the keys
        _check_box(self.lo_m, self.hi_m, "[carving] lo_m", "hi_m")
        return self


class FilteringConfig(_Section):
    """Open3D cloud filtering (pipeline/filtering.py)."""

    workspace_lo_m: tuple[float, float, float] | None = Field(
        (-0.015, -0.04, -0.04), description="crop box (world, m); None = no crop"
    )
    workspace_hi_m: tuple[float, float, float] | None = (0.06, 0.04, 0.04)
    outlier_neighbors: int = Field(16, ge=0, description="statistical outlier removal; 0 = off")
    outlier_std_ratio: float = 2.5
    outlier_method: Literal["components", "statistical"] = Field(
        "components",
        description="drop 26-connected voxel components smaller than min_component_voxels, "
        "or Open3D's statistical outlier removal (outlier_neighbors, outlier_std_ratio)",
    )
    min_component_voxels: int = Field(8, ge=1, description="smallest voxel component kept")
    cluster_eps_m: float = Field(0.0015, gt=0, description="DBSCAN neighbourhood")
    cluster_min_points: int = Field(4, ge=1)
    cluster_method: Literal["radius", "dbscan"] = Field(
        "radius", description="radius neighbours (SciPy graph components) or Open3D DBSCAN"
    )
    keep: Literal["base", "largest", "all"] = Field(
        "base", description="keep the cluster nearest the base (or the largest, or every cluster)"
    )
    downsample_m: float = Field(
        0.0, ge=0, description="voxel downsampling after filtering; 0 = off"
    )
    tube_trim: bool = Field(
        True, description="remove phantom volume outside the tube around a centerline"
    )
    # A run always knows the recording's catheter, whose dimensions win: these serve only
    # filter_cloud(catheter=None) (a bare cloud, e.g. in a benchmark).
    fallback_body_radius_m: float = Field(
        0.001, gt=0, description="tube trimming with no catheter known (else the catheter's)"
    )
    fallback_magnet_radius_m: float = Field(
        0.003, gt=0, description="tube trimming with no catheter known (else the catheter's)"
    )
    fallback_magnet_length_m: float = Field(
        0.005, ge=0, description="tube trimming with no catheter known (else the catheter's)"
    )
    trim_margin_voxels: float = Field(
        0.87, ge=0, description="extra radius in voxels (half a voxel diagonal)"
    )
    centerline_step_m: float = Field(
        0.001, gt=0, description="slab length of the trimming centerline"
    )
    centerline_method: Literal["track", "geodesic"] = Field(
        "track",
        description="trimming centerline: followed from the base by continuity (mean shift), "
        "or medians of slabs of geodesic distance",
    )
    track_kernel_voxels: float = Field(
        1.0, ge=0, description="tracking kernel radius: body radius plus this many voxels"
    )
    track_max_turn_rad: float = Field(0.35, gt=0, description="largest turn per step")
    section_slack_voxels: float = Field(
        2.0,
        description="a track cross-section wider than the hull's square round the body plus "
        "this many voxels holds a ghost block (then the small kernel); < 0 = always the kernel",
    )
    magnet_sections: bool = Field(
        False, description="centre the track on the magnet's sections (else straight on)"
    )
    trim_magnet: bool = Field(
        True, description="trim the magnet to its cylinder round the track (else keep as carved)"
    )
    magnet_trim_lead_m: float = Field(
        0.001, ge=0, description="the magnet's cylinder starts this far before its face"
    )
    magnet_margin_voxels: float = Field(
        2.0, ge=0, description="extra radius of the magnet's cylinder in voxels"
    )

    @model_validator(mode="after")
    def _box_not_inverted(self):  # an inverted crop would empty every frame's cloud
        if self.workspace_lo_m is not None and self.workspace_hi_m is not None:
            _check_box(
                self.workspace_lo_m,
                self.workspace_hi_m,
                "[filtering] workspace_lo_m",
                "workspace_hi_m",
            )
        return self


class UltrasoundConfig(_Section):
    """Simulated 2-D probe on a linear actuator (pipeline/ultrasound.py)."""

    enabled: bool = False
    slice_thickness_m: float = Field(0.0005, gt=0)
    speed_m_per_s: float = Field(0.01, gt=0)
    frame_rate_hz: float = Field(20.0, gt=0)
    direction_world: tuple[float, float, float] = Field(
        (1.0, 0.0, 0.0), description="actuator travel direction (world)"
    )
    normal_world: tuple[float, float, float] | None = Field(
        None, description="slice plane normal (world); None = the travel direction"
    )
    start_m: float | None = Field(
        None, description="probe start along the travel axis; None = cloud extent"
    )
    stop_m: float | None = None
    centre_fit: Literal["circle", "mean"] = Field(
        "circle", description="circle: fit each cross-section; mean: the thesis' plain average"
    )
    min_points: int = Field(6, ge=3, description="fewer points in a section: no centre")
    component_gap_m: float = Field(
        0.0012, gt=0, description="points closer than this form one section"
    )
    max_elongation: float = Field(
        3.0,
        gt=1,
        description="a section longer than this many widths is a grazing cut and is dropped",
    )
    max_width_factor: float = Field(
        1.8,
        gt=1,
        description="circle: a section wider across than this times the sweep's median is not "
        "the body (the magnet, cut through its end faces) and is dropped",
    )
    chain_slack_m: float = Field(
        0.0005, ge=0, description="circle: noise allowance when linking neighbouring centres"
    )
    chain_max_skip: int = Field(
        1, ge=1, description="circle: centres link across up to this many slices"
    )
    min_chain: int = Field(
        5, ge=1, description="circle: centres in shorter linked chains are strays and dropped"
    )


class FittingConfig(_Section):
    """Rigid-link fitter (pipeline/fitting/, thesis §2.4)."""

    n_links: int | Literal["auto"] = 5
    n_links_max: int = Field(30, ge=1, description="upper bound of the automatic number of links")
    auto_tolerance_m: float = Field(
        0.0001,
        gt=0,
        description="auto: fewest links whose chain stays this close to the centerline",
    )
    method: Literal["robust", "thesis"] = Field(
        "robust", description="thesis: the MATLAB algorithm as published (for comparison)"
    )
    base: Literal["points", "known"] = Field(
        "points", description="base joint from the first points, or at the origin of T_world_base"
    )
    length_m: float | None = Field(None, description="catheter length for the thesis method (m)")
    magnet_length_m: float = Field(
        0.0,
        ge=0,
        description="only without a catheter (a bare cloud, e.g. ultrasound centres): the tip's "
        "rigid magnet, fitted as a cylinder (m); ignored whenever a Catheter is known (every "
        "recording has one), whose own magnet_length_m is used",
    )
    hull_slice_axis_world: tuple[float, float, float] | None = Field(
        None,
        description="axis perpendicular to every camera's viewing direction (BigMag: world x); "
        "centres are measured in slices across it, exact for a visual hull (None = off)",
    )
    tube_constraint: bool = Field(
        True, description="with a Catheter: drop points farther from the axis than 1.8 x its radius"
    )
    magnet_fit: Literal["centroid", "cylinder"] = Field(
        "centroid",
        description="centroid: magnet centre from its points' centroid, axis from the body's end; "
        "cylinder: axis and end fitted to the magnet's own points",
    )
    use_known_length: bool = Field(
        False,
        description="tip one catheter length from the base when a Catheter is passed "
        "(worse on two-view carved clouds, whose magnet phantom bends the centerline's end)",
    )
    base_search_radius_m: float = Field(
        0.004, gt=0, description="the base is sought among points this close to the insertion axis"
    )
    march_step_m: float = Field(0.0025, gt=0, description="step of the coarse line-fit march")
    min_points: int = Field(8, ge=3, description="fewer points: the frame is dropped")
    bandwidth_m: float = Field(0.003, gt=0, description="half-width of the local centerline fit")
    centerline_step_m: float = Field(0.0005, gt=0, description="spacing of centerline samples")
    trim_factor: float = Field(
        2.5, gt=1, description="drop points farther than this x local median distance"
    )
    end_margin_m: float = Field(
        0.0015, ge=0, description="ends: skip this much next to the extreme points"
    )
    end_window_m: float = Field(
        0.002, gt=0, description="ends: extrapolate the point density over this"
    )
    detect_breaks: bool = Field(True, description="find where the curvature changes")
    break_tol_rad: float = Field(
        0.03, gt=0, description="turning-angle RMS a piecewise fit must reach"
    )
    break_max: int = Field(4, ge=0, description="at most this many curvature breaks")
    refine_tip: bool = Field(
        True, description="refine the magnet's tip from the silhouettes (pipeline/tip.py)"
    )
    refine_centerline: bool = Field(
        True,
        description="refine the body's centerline from the silhouettes (pipeline/centerline.py)",
    )
    moving_average: int = Field(1, ge=1, description="frames; 1 = off")
    moving_average_mode: Literal["causal", "centred"] = "causal"


class QualityConfig(_Section):
    """Consistency checks of every tracked frame (pipeline/quality.py, issue 13): a frame that
    fails one is ``suspect`` (the observers reject it); one whose refinement was refused is
    ``degraded`` (its noise inflated)."""

    length_tol: float = Field(
        0.05, gt=0, description="fitted length off the catheter's by more than this fraction"
    )
    base_tol_m: float = Field(
        0.001, gt=0, description="fitted base farther than this from the known base pose"
    )
    min_on_mask: float = Field(
        0.9,
        ge=0,
        le=1,
        description="least fraction of the re-projected centerline on each camera's mask",
    )
    max_unexplained: float = Field(
        0.15,
        ge=0,
        le=1,
        description="largest fraction of a mask farther than the tube (+ margin) from the shape",
    )
    margin_px: float = Field(
        3.0,
        ge=0,
        description="slack around the re-projected tube before a mask pixel is unexplained",
    )
    degraded_inflation: float = Field(
        3.0, ge=1, description="a degraded frame's vision noise is inflated by this factor"
    )
    tip_reach_m: float = Field(
        0.5e-3,
        gt=0,
        description="a tip whose 95 % ellipsoid (its covariance) reaches farther than this "
        "degrades the frame (issue 13's silent-error bound: 0.5 mm)",
    )
    min_cnr: float = Field(
        5.0,
        ge=0,
        description="a silhouette's contrast-to-noise ratio below this degrades the frame "
        "(a threshold's outline is biased inward at low contrast; the translucent-tube edge rests "
        "on its model)",
    )


class TrackingConfig(_Section):
    """Frame-to-frame tracking in the vision chain (pipeline/vision.py, issue 15): the next
    frame starts from this one. Off by default so that every frame of a run is independent
    (batch chunks equal a sequential run); ``cathtrack live`` turns it on."""

    warm_start: bool = Field(
        False,
        description="refine from the previous frame's shape, skipping carving, filtering and "
        "the cloud fit, while its refinements hold (a refused one re-runs the full chain)",
    )
    roi_margin_px: int = Field(
        48, ge=8, description="segment only the previous silhouettes' boxes grown by this"
    )
    full_every: int = Field(
        30,
        ge=1,
        description="each tracked frame searches 1/N of the images (a stripe of rows) outside "
        "the boxes, the whole image every N frames; silhouette found there runs the full chain",
    )
    camera_threads: int = Field(
        2,
        ge=1,
        description="a tracking chain segments its cameras on this many threads at once (the "
        "same masks; a live frame's latency, the second core being otherwise idle); 1 = one "
        "thread. Runs without warm_start use their cores for frames ([run] threads) instead",
    )


class PrbmConfig(_Section):
    """Pseudo-rigid-body model (pipeline/prbm.py, thesis §2.8)."""

    n_links: int = Field(5, ge=1, description="links of the physics-based PRBM (prbm_physics)")
    placement: Literal["start", "mid", "howell"] = "mid"
    estimators: list[str] = Field(
        ["prbm_initial", "prbm_physics", "prbm_identified", "prbm_cubic", "luenberger", "ekf"],
        description="model-based estimators of a run (pipeline/estimators.py)",
    )
    compliance_file: str | None = Field(
        None, description="identified compliance YAML (cathtrack identify); else self-identified"
    )
    identify_min_frames: int = Field(20, ge=3, description="fewer vision frames: no identification")
    max_delay_frames: int = Field(60, ge=0, description="largest field-to-shape delay searched")
    bootstrap: int = Field(100, ge=0, description="bootstrap resamples for confidence intervals")
    identify_method: Literal["output", "pinv"] = Field(
        "output", description="output: refine on predicted angles (robust); pinv: thesis eq. 2.35"
    )


class ObserverConfig(_Section):
    """Luenberger and EKF observers (pipeline/observers.py, thesis §2.8.5)."""

    luenberger_gain: float = Field(0.5, ge=0, le=1, description="thesis: 0.3, 0.5, 0.9")
    ekf_process_std_rad: float = Field(0.001, gt=0, description="per-frame model error walk")
    ekf_measurement_std_rad: float | None = Field(
        None, gt=0, description="vision angle noise; unset = estimated from the recording"
    )
    ekf_estimate_compliance: bool = False
    ekf_tip_std_m: float | None = Field(
        None,
        gt=0,
        description="refined silhouette tip noise per axis (fused by the EKF); "
        "unset = estimated from the recording",
    )


class LoggingConfig(_Section):
    """MCAP logging (pipeline/logger)."""

    mcap: bool = True
    image_every: int = Field(10, ge=1, description="log images every k-th frame")
    image_scale: float = Field(0.25, gt=0, le=1, description="image and mask preview scale")
    masks: bool = True
    image_format: Literal["jpeg", "png"] = "jpeg"
    jpeg_quality: int = Field(80, ge=1, le=100)


class RunConfig(_Section):
    """How ``cathtrack run`` executes (pipeline/run.py); the results do not depend on it."""

    threads: int = Field(
        0,
        ge=0,
        description="vision-pass threads, each with its own chain, on frames in parallel when "
        "frames are independent ([tracking] warm_start off); 0 = the cores this process may use",
    )


class Config(_Section):
    """The effective configuration of a run."""

    segmentation: SegmentationConfig = SegmentationConfig()
    carving: CarvingConfig = CarvingConfig()
    filtering: FilteringConfig = FilteringConfig()
    ultrasound: UltrasoundConfig = UltrasoundConfig()
    fitting: FittingConfig = FittingConfig()
    quality: QualityConfig = QualityConfig()
    tracking: TrackingConfig = TrackingConfig()
    prbm: PrbmConfig = PrbmConfig()
    observers: ObserverConfig = ObserverConfig()
    logging: LoggingConfig = LoggingConfig()
    run: RunConfig = RunConfig()
    report: bool = Field(True, description="write report.html with plots into the run folder")

    @classmethod
    def load(cls, path: str | Path | None) -> Config:
        if path is None:
            return cls()
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML: {e}") from None
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
        try:
            cfg = cls.model_validate(data)
        except ValidationError as e:  # one short line per bad key, not pydantic's report
            problems = "; ".join(_config_error(cls, d) for d in e.errors())
            raise ValueError(f"{path}: {problems}") from None
        # Files named in a config are relative to the config file, not to where one runs it.
        cf = cfg.prbm.compliance_file
        if cf and not Path(cf).is_absolute():
            cfg.prbm.compliance_file = str((path.parent / cf).resolve())
        return cfg

    def to_toml(self) -> str:
        return dumps_toml(self.model_dump(mode="json"))


def _config_error(model: type[BaseModel], err: dict) -> str:
    """``[section] key: problem (got value)``, with the nearest valid key for an unknown one."""
    import difflib

    loc = [str(x) for x in err["loc"]]
    where = f"[{'.'.join(loc[:-1])}] {loc[-1]}" if len(loc) > 1 else (loc[0] if loc else "config")
    if err["type"] == "extra_forbidden":
        for part in loc[:-1]:  # walk down to the section that has the unknown key
            field = model.model_fields.get(part)
            if field is None or not isinstance(field.annotation, type):
                break
            model = field.annotation
        close = difflib.get_close_matches(loc[-1], list(model.model_fields), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"{where}: unknown key{hint}"
    return f"{where}: {err['msg']} (got {err.get('input')!r})"


def _none_as_toml(v):
    """``v`` with every None as :data:`TOML_NONE` (TOML has no null; the sections read it back)."""
    if isinstance(v, dict):
        return {k: _none_as_toml(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_none_as_toml(x) for x in v]
    return TOML_NONE if v is None else v


def dumps_toml(data: dict) -> str:
    """``data`` (nested mappings of scalars and lists) as TOML, written by tomli-w; None is
    written as :data:`TOML_NONE`, which the config sections read back as None."""
    import tomli_w

    return tomli_w.dumps(_none_as_toml(data))
