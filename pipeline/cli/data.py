"""`cathtrack simulate` and `cathtrack import`: recordings made or brought in."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.cli.app import _cam_map, app


@app.command("simulate")
def simulate_cmd(
    scenario: str = typer.Argument(
        ...,
        help="constant-curvature (A1), bend-sweep (A2), two-curvature (A3), rotation (B2), "
        "circle (B1) or helix (C1-C4)",
    ),
    out: Path = typer.Option(..., "--out", "-o", help="recording folder to write"),
    frames: int | None = typer.Option(
        None, "--frames", "-n", min=1, help="frames (default: the protocol's)"
    ),
    seed: int = typer.Option(0, "--seed", "-s", help="seed of background texture and sensor noise"),
    rig: Path | None = typer.Option(
        None, "--rig", help="rig file (default: calibration/rigs/bigmag_synthetic.yaml)"
    ),
    workers: int = typer.Option(2, "--workers", "-j", min=1, help="render processes"),
    start: int = typer.Option(0, "--start", min=0, help="keep frames from this one on"),
    every: int = typer.Option(1, "--every", min=1, help="keep every k-th frame"),
    limit: int | None = typer.Option(None, "--limit", min=1, help="keep at most this many frames"),
    noise: float | None = typer.Option(None, "--noise", min=0.0, help="read noise (grey levels)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing OUT"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    image_format: str = typer.Option(
        "mcap",
        "--format",
        help="images in one recording.mcap (raw, lz4: ~10x faster to read, ~2.5x larger) "
        "or 'png' files",
    ),
) -> None:
    """Simulate one of the thesis' protocols and write it as a recording folder with truth.

    Geometric scenarios have exact known-curvature shapes; circle and helix solve the
    Kirchhoff rod under the field that reaches the magnet through a delay and a lag.

    Example: cathtrack simulate bend-sweep --out runs/sims/a2 --seed 1
    """
    from dataclasses import replace

    from pipeline.simulate.render import RenderConfig
    from pipeline.simulate.scenarios import SCENARIOS, simulate

    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    if image_format not in ("mcap", "png"):
        raise ValueError(f"--format must be 'mcap' or 'png', got {image_format!r}")
    config = RenderConfig() if noise is None else replace(RenderConfig(), noise_read_dn=noise)
    report = simulate(
        scenario,
        out,
        frames=frames,
        seed=seed,
        rig=rig,
        render_config=config,
        workers=workers,
        start=start,
        every=every,
        limit=limit,
        overwrite=overwrite,
        progress=not quiet,
        image_format=image_format,
    )
    typer.echo(report.summary())


# --- calibrate (calibration/: boards, intrinsics, extrinsics, report, check) ---


@app.command("import")
def import_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="recording folder to write"),
    rig: Path = typer.Option(..., "--rig", help="calibration rig YAML (cathtrack-rig/1)"),
    catheter: Path = typer.Option(
        ..., "--catheter", help="catheter YAML (recording.yaml's catheter: block) or a recording"
    ),
    video: list[str] = typer.Option(
        [], "--video", help="CAM=FILE: one video per camera (any container/codec FFmpeg reads)"
    ),
    images: list[str] = typer.Option(
        [], "--images", help="CAM=GLOB: an image sequence per camera (PNG, TIFF, JPEG, BMP)"
    ),
    times: list[str] = typer.Option(
        [], "--times", help="CAM=CSV: the images' times (columns file,t; header optional)"
    ),
    fps: float | None = typer.Option(
        None, "--fps", help="image times from a frame rate (name order), or with (?P<frame>)"
    ),
    name_pattern: str | None = typer.Option(
        None, "--name-pattern", help="regex on image names with (?P<t>...) or (?P<frame>...)"
    ),
    bayer: list[str] = typer.Option(
        [], "--bayer", help="CAM=RG|BG|GR|GB: raw Bayer images (first row's two colours)"
    ),
    background: list[str] = typer.Option(
        [], "--background", help="CAM=FILE: the camera's view without the catheter"
    ),
    video_clock: str = typer.Option(
        "first-frame",
        "--video-clock",
        help="video times: first-frame (0 s at each file's first frame), container (its own "
        "pts incl. start_time) or creation-time (+ its creation_time tag, Unix s)",
    ),
    field: Path | None = typer.Option(None, "--field", help="field log CSV (none: vision only)"),
    field_columns: str = typer.Option(
        "0,1,2,3", "--field-columns", help="t,bx,by,bz[,fx,fy,fz]: header names or 0-based indices"
    ),
    field_unit: str = typer.Option("T", "--field-unit", help="T, mT, uT or G (force always N)"),
    time_unit: str = typer.Option("s", "--time-unit", help="unit of the field log's times"),
    image_time_unit: str | None = typer.Option(
        None,
        "--image-time-unit",
        help="unit of --times / --name-pattern times (default --time-unit)",
    ),
    time_offset: float = typer.Option(
        0.0, "--time-offset", help="s added to the field log's times to put them on the image clock"
    ),
    max_gap: float | None = typer.Option(
        None,
        "--max-gap",
        help="s between field samples beyond which frames get no field "
        "(default: 3 median sample intervals)",
    ),
    pair_tolerance: float | None = typer.Option(
        None, "--pair-tolerance", help="s between paired frames (default: half a frame period)"
    ),
    name: str | None = typer.Option(None, "--name", help="recording name (default: OUT's name)"),
    image_format: str = typer.Option(
        "mcap",
        "--format",
        help="images in one recording.mcap (raw, lz4: ~10x faster to read) or 'png' files",
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="print what would be imported, write nothing"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing OUT"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Import a lab's own data: one video or image sequence per camera, the rig, the catheter
    and the field log, into a recording folder that `cathtrack run` reads.

    Cameras are paired by time (mutual nearest frames within --pair-tolerance); frames without
    a partner are listed, never paired with the next one. Video times are the container's
    time stamps counted from 0 s at each file's first frame unless --video-clock says
    otherwise (container: the stored pts with the container's start_time; creation-time:
    the creation_time tag added, Unix time). Images become mono 8- or 16-bit as stored
    (colour to grey, Bayer demosaiced). The field is interpolated linearly to each frame's
    time; frames before or after the log, or in a gap > --max-gap, get a NaN field and are
    tracked by vision alone. The recording's recording.yaml gets an `import:` section
    (sources, options, counts, unpaired frames, frames without a field).

    Examples:

      cathtrack import --out recordings/lab1 --rig rig.yaml --catheter catheter.yaml \\
        --video top=top.mp4 --video side=side.avi \\
        --field coils.csv --field-columns time,Bx,By,Bz --field-unit mT --time-unit s

      cathtrack import --out recordings/lab2 --rig rig.yaml --catheter recordings/old \\
        --images "top=raw/top_*.tiff" --images "side=raw/side_*.tiff" \\
        --bayer top=RG --bayer side=RG --name-pattern "_(?P<t>[0-9]+)\\.tiff$" \\
        --image-time-unit us

      cathtrack import --dry-run ... (prints cameras, frames, pairs, field coverage)
    """
    from pipeline.importing import ImportOptions, describe_plan, plan_import, run_import

    opts = ImportOptions(
        out=out,
        rig=rig,
        catheter=catheter,
        videos=_cam_map(video, "--video"),
        images=_cam_map(images, "--images"),
        times=_cam_map(times, "--times"),
        bayer=_cam_map(bayer, "--bayer"),
        backgrounds=_cam_map(background, "--background"),
        fps=fps,
        name_pattern=name_pattern,
        image_time_unit=image_time_unit,
        video_clock=video_clock,
        field=field,
        field_columns=field_columns,
        field_unit=field_unit,
        time_unit=time_unit,
        time_offset_s=time_offset,
        max_gap_s=max_gap,
        pair_tolerance_s=pair_tolerance,
        name=name,
        overwrite=overwrite,
        image_format=image_format,
    )
    if out.exists() and not overwrite and not dry_run:
        raise ValueError(f"{out} exists (replace it with --overwrite)")
    plan = plan_import(opts)
    typer.echo(describe_plan(plan))
    if dry_run:
        typer.echo("dry run: nothing written")
        return
    path, _ = run_import(opts, plan=plan, progress=not quiet)
    typer.echo(f"wrote {path} ({len(plan.pairing)} frames)")


# --- live (pipeline/live/: cameras and field in, tip out) ---
