"""The `cathtrack` command line. Each command is a thin wrapper around a library function.

Exit codes, the same for every command: 0 done; 2 bad input (a missing or unreadable file, bad
data, a bad option), with one line ``error: <message>`` on stderr (:func:`_fail`); 1 the
command ran but its result failed (a run that tracked no frame, a batch with a failed
recording, a rig check over its thresholds).
"""

from __future__ import annotations

import os
from pathlib import Path

import typer
from typer.core import TyperGroup

try:  # typer >= 0.2x carries its own copy of click; its commands raise that copy's errors
    from typer._click.exceptions import NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover - typer on the click package
    from click.exceptions import NoArgsIsHelpError, UsageError


def _fail(message: str) -> None:
    """The one error exit: ``error: <message>`` as one line on stderr, exit code 2."""
    from rich.console import Console
    from rich.markup import escape

    line = " ".join(str(message).split())  # one line, whatever the message holds
    Console(stderr=True, soft_wrap=True, highlight=False).print(
        f"[bold red]error:[/] {escape(line)}"
    )
    raise typer.Exit(2)


def _usage_message(e: UsageError) -> str:
    """Click's own parameter errors, as one line with where to look."""
    where = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
    return f"{e.format_message()}{where}"


class _CleanErrors(TyperGroup):
    """Bad input is a short ``error: <message>`` on stderr and exit code 2, not a traceback.

    Library code raises ``ValueError`` (bad data, naming file/camera/frame) or ``OSError``
    (missing or unreadable files); click raises ``UsageError`` for a bad option or argument.
    Every command of every sub-app runs inside this ``invoke`` (and its options are parsed
    there), so all of them end in :func:`_fail`. ``CATHTRACK_DEBUG=1`` re-raises, for the
    full traceback.
    """

    def parse_args(self, ctx, args):
        try:
            return super().parse_args(ctx, args)
        except NoArgsIsHelpError:
            raise
        except UsageError as e:
            _fail(_usage_message(e))

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except NoArgsIsHelpError:
            raise  # `cathtrack calibrate` alone prints its help
        except UsageError as e:
            _fail(_usage_message(e))
        except (ValueError, OSError) as e:
            if os.environ.get("CATHTRACK_DEBUG", "") not in ("", "0"):
                raise
            if isinstance(e, OSError) and e.filename is not None and e.strerror:
                message = f"{e.filename}: {e.strerror}"  # not "[Errno 2] No such file ..."
            else:
                message = str(e) or type(e).__name__
            _fail(message)


app = typer.Typer(
    help="cathtrack: catheter shape and tip tracking from calibrated image pairs and the field.",
    no_args_is_help=True,
    add_completion=False,
    cls=_CleanErrors,
)
calibrate_app = typer.Typer(
    help="Calibrate cameras into one workspace frame.", no_args_is_help=True
)
validate_app = typer.Typer(help="Run the thesis' validation protocols.", no_args_is_help=True)
app.add_typer(calibrate_app, name="calibrate")
app.add_typer(validate_app, name="validate")


@app.command("config")
def config_cmd(
    path: Path | None = typer.Argument(None, help="a config TOML to validate and print in full"),
) -> None:
    """Print the effective configuration (the defaults without PATH) as TOML.

    Example: cathtrack config > my.toml
    """
    from pipeline.config import Config

    typer.echo(Config.load(path).to_toml(), nl=False)


@app.command("version")
def version_cmd() -> None:
    """Print the versions of cathtrack and its carving core."""
    from pipeline import __version__, _carving

    typer.echo(f"cathtrack {__version__} (carving core {_carving.version()})")


# Commands of later stages are added below, one block each (keep blocks independent).


@validate_app.command("prbm")
def validate_prbm_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="folder for results.json, report.md, plots"),
    recording: Path | None = typer.Option(
        None, "--recording", "-r", help="helix recording (default: simulate it into OUT/helix)"
    ),
    config: Path | None = typer.Option(None, "--config", "-c", help="config TOML"),
    vision: str = typer.Option(
        "pipeline", "--vision", help="'pipeline' (vision stages) or 'truth' (true angles + noise)"
    ),
    noise_rad: float = typer.Option(0.005, "--noise-rad", help="angle noise with --vision truth"),
    frames: int | None = typer.Option(None, "--frames", help="frames when simulating (1640)"),
    dropout: float = typer.Option(0.2, "--dropout", help="fraction of vision frames dropped"),
    seed: int = typer.Option(0, "--seed", help="seed of the dropout and the noise"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress output"),
) -> None:
    """Protocols C1-C4 (thesis §2.8, §3.4): the PRBM estimators on the helix recording.

    Identifies linear and cubic stiffness and the delay from the vision angles, runs the
    thesis' models (initial, identified, cubic, Luenberger 0.3/0.5/0.9) and the EKF, also
    with 20% of the vision frames dropped, and compares joint angles and tips with the truth.

    Example: cathtrack validate prbm --out runs/validate_prbm --recording recordings/helix
    """
    from pipeline.config import Config
    from pipeline.validate.prbm import validate_prbm

    res = validate_prbm(
        out,
        recording,
        Config.load(config),
        vision=vision,
        noise_rad=noise_rad,
        frames=frames,
        dropout=dropout,
        seed=seed,
        progress=not quiet,
    )
    for key in sorted(k for k in res if k.startswith("C4_") and k.endswith("_tip_rms_mm")):
        rms, worst = res[key], res[key[:-6] + "max_mm"]
        typer.echo(f"{key[3:-11]:>28}: tip RMS {rms:7.3f} mm, max {worst:7.3f} mm")
    typer.echo(f"delay {res['identify_delay_frames']} frames, cond {res['identify_cond']:.3g}")
    met = {k[7:]: v for k, v in res.items() if k.startswith("target_")}
    typer.echo(", ".join(f"{k}: {'met' if v else 'missed'}" for k, v in met.items()))
    typer.echo(f"wrote {out / 'results.json'} and {out / 'report.md'}")


@app.command("identify")
def identify_cmd(
    recording: Path = typer.Argument(..., help="recording folder (or any registered format)"),
    out: Path = typer.Option(..., "--out", "-o", help="compliance YAML to write"),
    config: Path | None = typer.Option(None, "--config", "-c", help="config TOML (vision stages)"),
    links: int | None = typer.Option(
        None, "--links", min=1, help="links of the chain (default: [fitting] n_links)"
    ),
    cubic: bool = typer.Option(
        True, "--cubic/--linear", help="cubic law (eq. 2.36) or linear (2.35; what a run writes)"
    ),
    delay: str = typer.Option(
        "auto", "--delay", help="'auto' (cross-correlation) or a number of frames"
    ),
    max_delay: int | None = typer.Option(
        None, "--max-delay", min=0, help="largest delay searched (frames; [prbm] max_delay_frames)"
    ),
    bootstrap: int | None = typer.Option(
        None, "--bootstrap", min=0, help="bootstrap resamples for 95% intervals ([prbm] bootstrap)"
    ),
    source: str = typer.Option(
        "vision",
        "--source",
        help="'vision': run the vision stages; 'truth': angles of the true centerline",
    ),
    method: str | None = typer.Option(
        None,
        "--method",
        help="'pinv': the thesis' equation-error fit; 'output': refined on the predicted angles "
        "([prbm] identify_method)",
    ),
) -> None:
    """Identify joint stiffness per joint and axis from a recording (thesis eq. 2.35, 2.36).

    Joint angles come from the vision stages (segmentation, carving, filtering, link fit) run
    once over the recording, or with --source truth from a synthetic recording's true centerline.
    The delay between commanded field and shape is estimated by cross-correlation and
    compensated. The identification is a run's (pipeline.estimators.identify_from_vision): with
    --linear and the same config, OUT equals the compliance.yaml of `cathtrack run`. Where the
    recording has truth, the physics stiffness (EI) and the true field delay are printed beside
    the identified values.

    Example: cathtrack identify recordings/helix --out runs/helix_C.yaml --links 3
    """
    from dataclasses import replace

    import numpy as np

    from pipeline.config import Config
    from pipeline.estimators import identify_from_angles, identify_from_vision, smoothed_fits
    from pipeline.kinematics import theta_from_centerline
    from pipeline.prbm import Prbm
    from pipeline.recording import open_recording

    if source not in ("vision", "truth"):
        raise ValueError(f"--source must be 'vision' or 'truth', got {source!r}")
    if delay != "auto" and not delay.isdigit():
        raise ValueError(f"--delay must be 'auto' or a number of frames >= 0, got {delay!r}")
    d = delay if delay == "auto" else int(delay)
    cfg = Config.load(config)
    rec = open_recording(recording, on_bad_frame="drop")
    n = links if links is not None else cfg.fitting.n_links
    if not isinstance(n, int):
        raise ValueError("give --links N (the configured [fitting] n_links is not a fixed number)")
    F = len(rec)
    has_truth = bool(getattr(rec, "has_truth", False))
    T = rec.T_world_base
    fields = np.asarray(rec.fields_world_T, dtype=np.float64)
    search = dict(delay=d, max_delay=max_delay, bootstrap=bootstrap, method=method)
    if source == "truth":
        if not has_truth:
            raise ValueError(f"{recording}: no truth.npz; use --source vision")
        truth = rec.truth_arrays()
        theta = np.stack([theta_from_centerline(truth["centerline"][f], n, T) for f in range(F)])
        model = identify_from_angles(rec, theta, fields, None, cfg, cubic, **search)
    else:
        from pipeline.run import vision_frames

        vision = vision_frames(recording, range(F), cfg)
        fits = smoothed_fits(vision, cfg, T)  # as a run's estimators take them
        typer.echo(f"vision: {sum(f is not None for f in fits)} of {F} frames fitted")
        fields = np.stack([np.asarray(v.field_world_T, dtype=np.float64) for v in vision])
        model = identify_from_vision(rec, vision, fits, cfg, cubic, n_links=n, **search)
    meta = dict(model.meta)
    meta.update({"recording": str(recording), "source": source, "frames": F})
    physics = Prbm.from_catheter(rec.catheter, n, placement="start").stiffness.linear_Nm_per_rad
    meta["physics_stiffness_linear_Nm_per_rad"] = physics.tolist()
    if has_truth:
        # The true lag of the field acting on the magnet behind the commanded one.
        from pipeline.compliance import estimate_delay

        acting = rec.truth_arrays()["field_acting"]
        longest = cfg.prbm.max_delay_frames if max_delay is None else max_delay
        meta["true_field_delay_frames"] = int(estimate_delay(fields, acting, longest))
    model = replace(model, meta=meta)
    model.save(out)
    typer.echo(f"{model.model} stiffness of {n} joints from {model.frames_used} frames ({source})")
    typer.echo(
        f"delay {model.delay_frames} frames"
        + (f" (true field lag {meta['true_field_delay_frames']})" if has_truth else "")
    )
    typer.echo(f"cond {model.cond:.3g}, torque residual RMS {model.residual_rms_Nm:.3g} N·m")
    ci = model.ci95_linear_Nm_per_rad
    for i in range(n):
        for a, ax in enumerate("xy"):
            band = "" if ci is None else f" [{ci[i, a, 0]:.4g}, {ci[i, a, 1]:.4g}]"
            cub = (
                f"  K3 {model.cubic_Nm_per_rad3[i, a]:+.3g} N·m/rad³"
                if model.model == "cubic"
                else ""
            )
            typer.echo(
                f"joint {i} {ax}: K1 {model.linear_Nm_per_rad[i, a]:.4g}{band} N·m/rad"
                f"  (physics {physics[i, a]:.4g}){cub}"
            )
    typer.echo(f"wrote {out}")


# --- MCAP files that other tools wrote, for run, batch and serve (pipeline/recording/mcap_input.py)
_IMAGE_TOPIC_OPT = typer.Option(
    [], "--image-topic", help="CAM=TOPIC for an MCAP another tool wrote (repeat per camera)"
)
_FIELD_TOPIC_OPT = typer.Option(
    None, "--field-topic", help="the field topic of such an MCAP (none: vision only)"
)
_RIG_OPT = typer.Option(None, "--rig", help="rig YAML for such an MCAP")
_CATHETER_OPT = typer.Option(
    None, "--catheter", help="catheter YAML or recording.yaml for such an MCAP"
)


def _recording_source(path: Path, image_topic: list[str], field_topic, rig, catheter):
    """``path``, or ``path`` with the reader options of an MCAP another tool wrote (the one
    helper of run, batch and serve). Example: ``--image-topic top=/cam0/image --image-topic
    side=/cam1/image --field-topic /coils/field --rig rig.yaml --catheter catheter.yaml``."""
    from pipeline.recording import RecordingSource

    if not (image_topic or field_topic or rig or catheter):
        return path
    if not image_topic:
        raise ValueError("--field-topic, --rig and --catheter need --image-topic CAM=TOPIC")
    options = {"image_topics": _cam_map(image_topic, "--image-topic"), "field_topic": field_topic}
    if rig is not None:
        options["rig"] = str(rig)
    if catheter is not None:
        options["catheter"] = str(catheter)
    return RecordingSource(path, options)


@app.command("run")
def run_cmd(
    recording: Path = typer.Argument(..., help="recording folder (or any registered format)"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder to write"),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="config TOML (see `cathtrack config`)"
    ),
    no_mcap: bool = typer.Option(False, "--no-mcap", help="do not write run.mcap"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    image_topic: list[str] = _IMAGE_TOPIC_OPT,
    field_topic: str | None = _FIELD_TOPIC_OPT,
    rig: Path | None = _RIG_OPT,
    catheter: Path | None = _CATHETER_OPT,
) -> None:
    """Track shape and tip in every frame of a recording; write the run folder.

    The folder holds run.mcap (open it in Foxglove with pipeline/logger/layout.json),
    results.csv (one row per frame and estimator), summary.json and config.toml.

    Example: cathtrack run recordings/sample --out runs/sample

    An MCAP another tool wrote: cathtrack run lab.mcap --out runs/lab --image-topic
    top=/cam0/image --image-topic side=/cam1/image --field-topic /coils/field --rig rig.yaml
    --catheter catheter.yaml
    """
    from pipeline.config import Config
    from pipeline.run import run_recording

    cfg = Config.load(config)
    if no_mcap:
        cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"mcap": False})})
    source = _recording_source(recording, image_topic, field_topic, rig, catheter)
    summary = run_recording(source, out, cfg, progress=not quiet)
    _print_summary(summary, out)
    if summary["frames"] and not summary["processed"]:
        raise typer.Exit(1)  # nothing tracked: a script must not take this for success


def _print_summary(summary: dict, out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    n_drop = len(summary["dropped"])
    console.print(
        f"[bold]{summary['recording']}[/]: {summary['processed']}/{summary['frames']} frames tracked, "
        f"{n_drop} dropped -> {out}"
    )
    for d in summary["dropped"][:5]:
        console.print(f"  dropped frame {d['frame']}: {d['reason']}")
    if summary["tip_error"]:
        t = Table(title="tip error against truth (mm)")
        for col in ("estimator", "n", "mean", "std", "RMS", "max"):
            t.add_column(col, justify="right")
        for name, e in summary["tip_error"].items():
            t.add_row(
                name,
                str(e["n"]),
                *(f"{e[k]:.3f}" for k in ("mean_mm", "std_mm", "rms_mm", "max_mm")),
            )
        console.print(t)
    if summary["timings"]:
        stages = ", ".join(f"{k} {v['median_ms']:.1f} ms" for k, v in summary["timings"].items())
        console.print(f"median time per frame: {stages}")


# --- report (pipeline/report.py) ---
@app.command("report")
def report_cmd(
    run_dir: Path = typer.Argument(..., help="run folder written by `cathtrack run`"),
) -> None:
    """Write RUN_DIR/report.html (tables and PNG plots in RUN_DIR/report/) from the run folder.

    Reads only summary.json, results.csv and config.toml: tip error table per estimator,
    error and trajectory plots, time per stage, dropped frames, config and versions.

    Example: cathtrack report runs/sample
    """
    from pipeline.report import write_run_report

    typer.echo(f"wrote {write_run_report(run_dir)}")


# --- batch (pipeline/batch.py) ---
@app.command("batch")
def batch_cmd(
    recordings: list[Path] = typer.Argument(
        ..., help="recording folders or BigMag tracker CSV files", exists=True
    ),
    out: Path = typer.Option(
        ..., "--out", help="batch output folder: one run folder per recording"
    ),
    scheduler: str | None = typer.Option(
        None, "--scheduler", help="address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786"
    ),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="embedded LocalCluster workers (default: one per core)"
    ),
    chunk: int = typer.Option(16, "--chunk", min=1, help="frames per vision task"),
    config: Path | None = typer.Option(None, "--config", help="config TOML (default: built-in)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
    image_topic: list[str] = _IMAGE_TOPIC_OPT,
    field_topic: str | None = _FIELD_TOPIC_OPT,
    rig: Path | None = _RIG_OPT,
    catheter: Path | None = _CATHETER_OPT,
) -> None:
    """Run many recordings on Dask; skip those already complete; write DIR/batch_summary.{csv,md}.

    Vision stages run in chunks of frames across workers, the stateful stages in frame order.
    Exit code 1 if any recording failed (the others still finish).

    Example: cathtrack batch recordings/sample runs/sims/* --out runs/batch --workers 2
    """
    from pipeline.batch import STATUS_FAILED, print_table, run_batch
    from pipeline.config import Config

    if scheduler and workers:
        typer.echo(
            "--workers is ignored with --scheduler (the cluster has its own workers)", err=True
        )
    sources = [_recording_source(r, image_topic, field_topic, rig, catheter) for r in recordings]
    outcomes = run_batch(
        [s if not isinstance(s, Path) else str(s) for s in sources],
        out,
        Config.load(config),
        scheduler=scheduler,
        workers=workers,
        chunk=chunk,
        progress=not quiet,
    )
    print_table(outcomes)
    typer.echo(f"batch summary: {out / 'batch_summary.md'}")
    if any(o.status == STATUS_FAILED for o in outcomes):
        raise typer.Exit(1)


# --- replay and serve (pipeline/replay.py, pipeline/serve.py) ---
@app.command("replay")
def replay_cmd(
    run_mcap: Path = typer.Argument(..., help="a run's run.mcap"),
    out: Path = typer.Option(
        ..., "--out", "-o", help="folder for results.csv, replay.json, config.toml"
    ),
    recording: Path | None = typer.Option(
        None, "--recording", help="the recording (default: the path the run logged)"
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="replay with another config TOML"
    ),
) -> None:
    """Re-run the fitter, PRBM and observers from a run's logged clouds and fields (no images).

    With the run's own config the results.csv is the run's; with --config it shows what other
    estimator settings would have given on the same clouds.

    Example: cathtrack replay runs/sample/run.mcap --out runs/sample-replay
    """
    from pipeline.config import Config
    from pipeline.replay import replay

    info = replay(
        run_mcap, out, recording=recording, config=Config.load(config) if config else None
    )
    typer.echo(
        f"replayed {info['frames']} frames ({info['with_cloud']} with a cloud) -> {out / 'results.csv'}"
    )


@app.command("serve")
def serve_cmd(
    source: Path = typer.Argument(..., help="a run's run.mcap, or a recording to run live"),
    speed: float = typer.Option(
        1.0, "--speed", help="playback rate: 1 = the recording's rate, 10 = ten times faster"
    ),
    host: str = typer.Option(
        "127.0.0.1", "--host", help="interface to listen on (loopback by default)"
    ),
    port: int = typer.Option(8765, "--port", help="WebSocket port (0 = any free port)"),
    wait: float = typer.Option(
        300.0, "--wait", help="seconds to wait for the Foxglove app to connect"
    ),
    hold: float = typer.Option(
        5.0, "--hold", help="seconds to keep serving after the last message"
    ),
    loop: int = typer.Option(1, "--loop", help="play a run MCAP this many times"),
    inputs_only: bool = typer.Option(
        False, "--inputs-only", help="for a recording: stream its inputs, do not run"
    ),
    config: Path | None = typer.Option(None, "--config", "-c", help="config TOML for a live run"),
    image_topic: list[str] = _IMAGE_TOPIC_OPT,
    field_topic: str | None = _FIELD_TOPIC_OPT,
    rig: Path | None = _RIG_OPT,
    catheter: Path | None = _CATHETER_OPT,
) -> None:
    """Stream a run or a live run of a recording to the Foxglove app over WebSocket.

    Open Foxglove, "Open connection" -> "Foxglove WebSocket" -> ws://127.0.0.1:8765, and import
    pipeline/logger/layout.json as the layout.

    Example: cathtrack serve runs/sample/run.mcap --speed 2
    """
    from pipeline.config import Config
    from pipeline.serve import serve

    source = _recording_source(source, image_topic, field_topic, rig, catheter)
    serve(source, speed=speed, host=host, port=port, wait_s=wait, hold_s=hold, loop=loop,
          config=Config.load(config), inputs_only=inputs_only, echo=typer.echo)  # fmt: skip


# --- simulate (pipeline/simulate/scenarios.py) ---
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
def _calib_paths(items: list[str], what: str) -> dict[str, list[Path]]:
    """Parse repeated NAME=GLOB (or NAME=PATH) arguments into sorted path lists per camera."""
    import glob as _glob

    out: dict[str, list[Path]] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"{what}: expected CAMERA=PATH_OR_GLOB, got {item!r}")
        name, pattern = item.split("=", 1)
        paths = sorted(Path(p) for p in _glob.glob(pattern)) or [Path(pattern)]
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise ValueError(f"{what}: camera {name}: no such file {missing[0]}")
        out.setdefault(name, []).extend(paths)
    return out


def _squares(text: str) -> tuple[int, int]:
    """``--squares 22x15`` as (22, 15)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise ValueError(f"--squares must be COLUMNSxROWS, e.g. 22x15, got {text!r}")
    return int(parts[0]), int(parts[1])


@calibrate_app.command("board")
def calibrate_board_cmd(
    out: Path = typer.Argument(..., help="output stem: writes STEM.yaml, STEM.png, STEM.pdf"),
    board_type: str = typer.Option("charuco", "--type", help="charuco or chessboard"),
    squares: str = typer.Option("22x15", "--squares", help="squares across x down, e.g. 22x15"),
    square_mm: float = typer.Option(5.0, "--square-mm", help="square edge (mm)"),
    marker_mm: float = typer.Option(3.75, "--marker-mm", help="ChArUco marker edge (mm)"),
    dictionary: str = typer.Option("DICT_5X5_250", "--dictionary", help="cv2.aruco dictionary"),
    legacy: bool = typer.Option(False, "--legacy", help="pre-OpenCV-4.6 ChArUco layout"),
    name: str | None = typer.Option(None, "--name", help="board name (default: the stem)"),
    dpi: float = typer.Option(600.0, "--dpi", help="PNG resolution (pixels per inch, about)"),
    from_file: Path | None = typer.Option(None, "--from", help="render an existing board YAML"),
) -> None:
    """Define a calibration board (YAML) and render it printable at true scale (PNG + PDF).

    The margin states the geometry and holds a 50 mm ruler; print at 100 %.

    Example: cathtrack calibrate board boards/bigmag --squares 22x15 --square-mm 5 --marker-mm 3.75
    """
    from calibration.boards import Board, render_printable

    if from_file is not None:
        board = Board.load(from_file)
    else:
        sx, sy = _squares(squares)
        board = Board(
            squares=(sx, sy),
            square_m=square_mm * 1e-3,
            type=board_type,
            marker_m=marker_mm * 1e-3 if board_type == "charuco" else None,
            dictionary=dictionary,
            legacy_pattern=legacy,
            name=name or out.name,
        )
    board.save(out.with_suffix(".yaml"))
    png, pdf = render_printable(board, out, dpi=dpi)
    typer.echo(f"{board.describe()}\nwrote {out.with_suffix('.yaml')}, {png}, {pdf}")


@calibrate_app.command("intrinsics")
def calibrate_intrinsics_cmd(
    images: list[Path] = typer.Argument(..., help="images of the board (one camera)", exists=True),
    board_file: Path = typer.Option(..., "--board", "-b", help="board YAML"),
    camera: str = typer.Option(..., "--camera", help="camera name, e.g. top"),
    out: Path = typer.Option(..., "--out", "-o", help="intrinsics YAML to write"),
    model: str = typer.Option(
        "k1k2p1p2k3", "--model", help="distortion: none, k1, k1k2, k1k2k3, k1k2p1p2, k1k2p1p2k3"
    ),
    fix_aspect: bool = typer.Option(False, "--fix-aspect", help="fx = fy (CALIB_FIX_ASPECT_RATIO)"),
    reject_factor: float = typer.Option(
        3.0, "--reject-factor", help="reject views above this x the median RMS (0: keep all)"
    ),
    window: int | None = typer.Option(
        None, "--window", help="chessboard sub-pixel half-window (default: follows the spacing)"
    ),
    min_views: int = typer.Option(5, "--min-views", help="fewest usable views"),
) -> None:
    """Calibrate one camera's intrinsics (calibrateCameraExtended) with per-view errors.

    Views far above the median error are rejected (with the reason) and the camera is
    recalibrated. Prints fx, fy, cx, cy and distortion with standard deviations.

    Example: cathtrack calibrate intrinsics shots/top_*.png --board boards/bigmag.yaml --camera top --out top.yaml
    """
    from calibration.boards import Board
    from calibration.intrinsics import calibrate_images

    res = calibrate_images(
        list(images),
        Board.load(board_file),
        camera,
        half_window_px=window,
        model=model,
        fix_aspect_ratio=fix_aspect,
        reject_factor=reject_factor or None,
        min_views=min_views,
    )
    res.save(out)
    typer.echo(res.summary())
    typer.echo(f"wrote {out}")


@calibrate_app.command("rig")
def calibrate_rig_cmd(
    intrinsics: list[str] = typer.Option(
        ..., "--intrinsics", "-i", help="CAMERA=INTRINSICS.yaml, once per camera"
    ),
    board_file: Path = typer.Option(..., "--board", "-b", help="board YAML of the rig views"),
    out: Path = typer.Option(..., "--out", "-o", help="rig file to write"),
    origin: list[str] = typer.Option(
        [], "--origin", help="(a) CAMERA=IMAGE of the board at the world origin, once per camera"
    ),
    views: list[str] = typer.Option(
        [], "--views", help="(b) CAMERA=GLOB of synchronised views (sorted; same count per camera)"
    ),
    reference_view: int = typer.Option(
        0, "--reference-view", help="(b) index of the view whose board pose defines the world"
    ),
    board_pose: Path | None = typer.Option(
        None, "--board-pose", help="YAML with T_world_board (4x4, m) of the origin/reference board"
    ),
    report: bool = typer.Option(True, "--report/--no-report", help="also write the HTML report"),
) -> None:
    """Pose all cameras in one world frame and write the rig file (with provenance).

    (a) --origin: one board at the world origin seen by every camera (solvePnP each).
    (b) --views: synchronised views (stereoCalibrate per pair, then bundle adjustment),
    anchored by --reference-view. Without --board-pose the reference board frame is the world.

    Example: cathtrack calibrate rig -i top=top.yaml -i side=side.yaml -b boards/bigmag.yaml --origin top=o_top.png --origin side=o_side.png --board-pose fixture.yaml --out calibration/rigs/lab.yaml
    """
    import numpy as np
    import yaml

    from calibration.boards import Board
    from calibration.extrinsics import (
        detect_synchronised,
        extrinsics_from_origin_board,
        extrinsics_from_views,
    )
    from calibration.intrinsics import IntrinsicsResult, detect

    if bool(origin) == bool(views):
        raise ValueError("give either --origin (procedure a) or --views (procedure b)")
    intr = {
        n: IntrinsicsResult.load(p[0]) for n, p in _calib_paths(intrinsics, "--intrinsics").items()
    }
    board = Board.load(board_file)
    T_wb = None
    if board_pose is not None:
        pose = yaml.safe_load(board_pose.read_text())
        if not isinstance(pose, dict) or "T_world_board" not in pose:
            raise ValueError(f"{board_pose}: no T_world_board (4x4, m)")
        T_wb = np.asarray(pose["T_world_board"], dtype=float)
        if T_wb.shape != (4, 4):
            raise ValueError(f"{board_pose}: T_world_board must be 4x4")
    if origin:
        dets = {}
        for n, paths in _calib_paths(origin, "--origin").items():
            d, why = detect(board, paths[0], str(paths[0]))
            if d is None:
                raise ValueError(f"camera {n}: no board in {paths[0]}: {why}")
            dets[n] = d
        missing = set(intr) - set(dets)
        if missing:
            raise ValueError(f"no --origin image for cameras {sorted(missing)}")
        rc = extrinsics_from_origin_board(intr, dets, board, T_wb)
    else:
        ims = _calib_paths(views, "--views")
        missing = set(intr) - set(ims)
        if missing:
            raise ValueError(f"no --views for cameras {sorted(missing)}")
        dets, _why = detect_synchronised(board, {n: ims[n] for n in intr}, intr)
        rc = extrinsics_from_views(intr, dets, board, reference_view, T_wb)
    rc.save(out)
    for n, cam in rc.rig.cameras.items():
        c = cam.center_world * 1e3
        typer.echo(f"{n}: centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) mm, "
                   f"extrinsic RMS {rc.extrinsic_rms_px()[n]:.4f} px")  # fmt: skip
    for p in rc.pairs:
        typer.echo(
            f"{p['a']}-{p['b']}: stereo RMS {p['rms_px']:.4f} px, baseline {p['baseline_m'] * 1e3:.3f} mm"
        )
    typer.echo(f"wrote {out}")
    if report:
        from calibration.report import write_report

        typer.echo(f"report {write_report(out)}")


@calibrate_app.command("report")
def calibrate_report_cmd(
    rig: Path = typer.Argument(
        ..., help="rig file written by `cathtrack calibrate rig`", exists=True
    ),
    max_rms: float = typer.Option(0.5, "--max-rms", help="intrinsic/extrinsic RMS limit (px)"),
    min_views: int = typer.Option(8, "--min-views", help="fewest views per camera to pass"),
    min_coverage: float = typer.Option(
        0.6, "--min-coverage", help="image cells with corners (0-1)"
    ),
) -> None:
    """Write the HTML report (PNG plots, parameter table, pass/fail verdict) beside the rig file.

    Example: cathtrack calibrate report calibration/rigs/lab.yaml
    """
    from calibration.report import Thresholds, write_report

    th = Thresholds(intrinsic_rms_px=max_rms, extrinsic_rms_px=max_rms, min_views=min_views,
                    coverage=min_coverage)  # fmt: skip
    typer.echo(f"wrote {write_report(rig, th)}")


@calibrate_app.command("check")
def calibrate_check_cmd(
    rig: Path = typer.Argument(..., help="rig file to check", exists=True),
    images: list[str] = typer.Argument(..., help="CAMERA=GLOB of held-out synchronised views"),
    board_file: Path = typer.Option(..., "--board", "-b", help="board YAML"),
    out: Path | None = typer.Option(
        None, "--out", help="JSON result (default: RIG stem + .check.json, read by the report)"
    ),
    max_rms: float = typer.Option(0.5, "--max-rms", help="reprojection RMS limit (px)"),
    max_distance_rms_mm: float = typer.Option(
        0.25, "--max-distance-rms-mm", help="RMS limit of corner distance errors (mm)"
    ),
    max_distance_mm: float = typer.Option(
        1.0, "--max-distance-mm", help="limit of the worst corner distance error (mm)"
    ),
) -> None:
    """Check a rig on held-out views: reprojection (px) and triangulated corner distances (mm).

    Exit code 1 if a threshold is exceeded.

    Example: cathtrack calibrate check calibration/rigs/lab.yaml top='held/*_top.png' side='held/*_side.png' -b boards/bigmag.yaml
    """
    from calibration import Rig
    from calibration.boards import Board
    from calibration.check import CheckThresholds, check_images

    th = CheckThresholds(max_rms, max_rms, max_distance_rms_mm, max_distance_mm)
    res = check_images(Rig.load(rig), Board.load(board_file), _calib_paths(images, "IMAGES"), th)
    res.save(out or rig.with_name(rig.stem + ".check.json"))
    typer.echo(res.summary())
    if not res.passed:
        raise typer.Exit(1)


@validate_app.command("vision")
def validate_vision_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="folder for results.json, report.md, plots"),
    config: Path | None = typer.Option(None, "--config", "-c", help="config TOML"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress output"),
) -> None:
    """Protocols A1-A3 and B2-B3 (thesis §2.5-2.6, §3.2-3.3) through the whole vision chain.

    Simulates the scenarios it needs into OUT/scenarios (cached), runs segmentation, carving,
    filtering, the link fitter and the ultrasound sweep, and writes OUT/results.json and
    OUT/report.md with the thesis' numbers beside ours.

    Example: cathtrack validate vision --out runs/validate_vision
    """
    from pipeline.config import Config
    from pipeline.validate.vision import validate_vision

    res = validate_vision(out, Config.load(config), progress=not quiet)
    typer.echo(f"wrote {out}/report.md and {out}/results.json")
    for key in (
        "A1_radius_global_err_pct",
        "A2_radius_err_mean_pct",
        "B2_x_err_pct",
        "tip_err_rms_mm",
    ):
        typer.echo(f"  {key} = {res[key]:.3f}")


# --- import (pipeline/importing/: a lab's videos or image sequences and field log) ---
def _cam_map(items: list[str], option: str) -> dict[str, str]:
    """``["top=a.mp4", "side=b.avi"]`` -> {"top": "a.mp4", "side": "b.avi"}."""
    out: dict[str, str] = {}
    for item in items:
        cam, sep, value = item.partition("=")
        if not sep or not cam.strip() or not value.strip():
            raise ValueError(f"{option} takes CAM=VALUE (e.g. {option} top=...), got {item!r}")
        if cam.strip() in out:
            raise ValueError(f"{option}: camera {cam.strip()!r} given twice")
        out[cam.strip()] = value.strip()
    return out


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
def _live_map(items: list[str], option: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        cam, sep, value = item.partition("=")
        if not sep or not cam.strip() or not value.strip():
            raise ValueError(f"{option} takes CAMERA=VALUE, got {item!r}")
        if cam.strip() in out:
            raise ValueError(f"{option}: camera {cam.strip()!r} given twice")
        out[cam.strip()] = value.strip()
    return out


@app.command("live")
def live_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="session folder (session.mcap, summary)"),
    source: str = typer.Option("replay", "--source", help="replay, aravis or opencv"),
    recording: Path | None = typer.Option(None, "--recording", "-r", help="replay: a recording"),
    inputs: list[str] = typer.Option(
        [], "--input", "-i", help="aravis: CAMERA=DEVICE[@x,y,w,h]; opencv: CAMERA=INDEX|FILE"
    ),
    rig: Path | None = typer.Option(None, "--rig", help="cameras: the rig file"),
    catheter: Path | None = typer.Option(
        None, "--catheter", help="cameras: YAML with catheter and T_world_base (a recording.yaml)"
    ),
    background: list[str] = typer.Option(
        [], "--background", help="cameras: CAMERA=PNG, the catheter-free image of each camera"
    ),
    config: Path | None = typer.Option(None, "--config", "-c", help="config TOML of the chain"),
    speed: float = typer.Option(1.0, "--speed", help="replay: K times the recording's rate"),
    rate_hz: float | None = typer.Option(None, "--rate-hz", help="replay: a fixed frame rate"),
    loop: int = typer.Option(1, "--loop", min=1, help="replay: play the recording N times"),
    preload: bool = typer.Option(False, "--preload", help="replay: decode every frame first"),
    frame_rate_hz: float | None = typer.Option(
        None, "--fps", help="aravis: set the cameras' frame rate; the recording's nominal rate"
    ),
    field: str = typer.Option(
        "none", "--field", help="none, udp://127.0.0.1:PORT, zmq://127.0.0.1:PORT (binds)"
    ),
    field_max_age_ms: float = typer.Option(50.0, "--field-max-age-ms", help="oldest field used"),
    tip: str = typer.Option("tcp://127.0.0.1:5555", "--tip", help="ZeroMQ PUB of the tips"),
    ws_port: int = typer.Option(8765, "--ws-port", help="Foxglove WebSocket port (0: any)"),
    ws_host: str = typer.Option("127.0.0.1", "--ws-host", help="Foxglove WebSocket address"),
    no_view: bool = typer.Option(False, "--no-view", help="no Foxglove WebSocket view"),
    queue_size: int = typer.Option(2, "--queue", min=1, help="pairs waiting for the chain"),
    pair_tolerance_ms: float = typer.Option(5.0, "--pair-tolerance-ms", help="pairing window"),
    pair_key: str = typer.Option("host", "--pair-by", help="host or device time stamps"),
    no_record: bool = typer.Option(False, "--no-record", help="do not write session.mcap"),
    record_compression: str = typer.Option("lz4", "--record-compression", help="lz4/zstd/none"),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="stop after N pairs"),
    duration_s: float | None = typer.Option(None, "--duration-s", help="stop after S seconds"),
) -> None:
    """Track live: image pairs from cameras (or a replayed recording) and the field in, the
    tip out on a ZeroMQ PUB socket, the Foxglove view, and session.mcap for `cathtrack run`.

    Ctrl-C or SIGTERM ends the session cleanly (session.mcap closed, live_summary.json).

    Example: cathtrack live --source replay -r recordings/sample --speed 4 --out runs/live

    Example: cathtrack live --source aravis -i top=Teledyne-1 -i side=Teledyne-2 --rig lab.yaml
    --catheter recording.yaml --background top=bg_top.png --background side=bg_side.png
    --field zmq://127.0.0.1:5556 --out runs/live
    """
    from pipeline.config import Config
    from pipeline.live.field_input import open_field_input
    from pipeline.live.session import (
        LiveConfig,
        first_frame,
        replay_setup,
        run_session,
        setup_from_files,
    )
    from pipeline.live.sources import open_source

    live = LiveConfig(
        queue_size=queue_size,
        pair_tolerance_ms=pair_tolerance_ms,
        pair_key=pair_key,
        field_max_age_ms=field_max_age_ms,
        tip_endpoint=tip,
        ws_host=ws_host,
        ws_port=None if no_view else ws_port,
        record=not no_record,
        record_compression=record_compression,
    )
    cfg = Config.load(config)
    if "warm_start" not in cfg.tracking.model_fields_set:
        # live tracks frame to frame unless the config says otherwise (issue 15: the
        # chain refined from the last shape in the last silhouettes' boxes)
        cfg.tracking.warm_start = True
    warmup = None
    if source == "replay":
        if recording is None:
            raise ValueError("--source replay needs --recording PATH")
        src = open_source(
            "replay", recording, speed=speed, rate_hz=rate_hz, loop=loop, preload=preload
        )
        setup = replay_setup(src.rec)
        warmup = first_frame(src.rec)
    elif source in ("aravis", "opencv"):
        cams = _live_map(inputs, "--input")
        if not cams or rig is None or catheter is None:
            raise ValueError(f"--source {source} needs --input CAMERA=..., --rig and --catheter")
        setup = setup_from_files(
            rig, catheter, _live_map(background, "--background"), list(cams), frame_rate_hz or 30.0
        )
        options = {"frame_rate_hz": frame_rate_hz} if source == "aravis" else {}
        src = open_source(source, cams, **options)
    else:
        raise ValueError(f"--source must be replay, aravis or opencv, got {source!r}")
    field_input = open_field_input(field)
    try:
        summary = run_session(
            src,
            setup,
            cfg,
            live,
            out,
            field_input=field_input,
            max_frames=max_frames,
            duration_s=duration_s,
            warmup=warmup,
            echo=typer.echo,
        )
    finally:
        src.close()
    typer.echo(f"wrote {out / 'live_summary.json'}")
    if summary["interrupted_by"]:
        raise typer.Exit(130 if summary["interrupted_by"] == "SIGINT" else 143)


@validate_app.command("imaging")
def validate_imaging_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="folder for results.json, report.md"),
    frames: int | None = typer.Option(
        None, "--frames", "-n", min=1, help="frames per condition (40; 6 with --quick)"
    ),
    conditions: str | None = typer.Option(
        None, "--conditions", help="comma-separated condition names (default: all)"
    ),
    quick: bool = typer.Option(False, "--quick", help="a small version: 6 frames per condition"),
    seed: int = typer.Option(0, "--seed", help="seed of textures, noise and perturbations"),
    config: Path | None = typer.Option(None, "--config", "-c", help="config TOML"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress output"),
) -> None:
    """The vision chain under realistic imaging (issue 13): sensor noise (EMVA 1288), Bayer,
    shadows, illumination, flicker, JPEG, light and low-contrast catheters, motion blur,
    occlusion, calibration error, another rig and no background images.

    Each condition renders the same moving catheter into OUT/recordings (cached), runs it
    through `cathtrack run`'s chain with the config into OUT/runs, and writes OUT/results.json
    and OUT/report.md: tip mean/RMS/p99/max, dropped and flagged frames, silent errors,
    coverage, and the perfect-method bound under calibration error.

    Example: cathtrack validate imaging --out runs/validate_imaging --conditions clean,shadow
    """
    from pipeline.config import Config
    from pipeline.validate.imaging import CONDITIONS, validate_imaging

    names = None
    if conditions:
        names = [c.strip() for c in conditions.split(",") if c.strip()]
        unknown = [c for c in names if c not in CONDITIONS]
        if unknown:
            raise ValueError(
                f"--conditions: unknown {', '.join(unknown)}; known: {', '.join(CONDITIONS)}"
            )
    n = frames if frames is not None else (6 if quick else 40)
    doc = validate_imaging(
        out, frames=n, conditions=names, seed=seed, config=Config.load(config),
        progress=not quiet,
    )  # fmt: skip
    typer.echo(f"wrote {out / 'report.md'} and {out / 'results.json'}")
    crashed = [k for k, r in doc["conditions"].items() if "crashed" in r]
    if crashed:
        typer.echo(f"crashed under: {', '.join(crashed)}", err=True)
        raise typer.Exit(1)  # ran, but the chain raised under some conditions


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
