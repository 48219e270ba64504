"""`cathtrack run`, `report`, `batch`, `replay`, `recover`, `serve`, `identify`, `config`, `version`."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.cli.app import _cam_map, app, esc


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
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace what --out holds (its run files are removed first)"
    ),
    image_topic: list[str] = _IMAGE_TOPIC_OPT,
    field_topic: str | None = _FIELD_TOPIC_OPT,
    rig: Path | None = _RIG_OPT,
    catheter: Path | None = _CATHETER_OPT,
    threads: int | None = typer.Option(
        None,
        "--threads",
        min=0,
        help="frames through the vision chain at once (default \\[run] threads; 0 = the cores); "
        "the results are the same with any number",
    ),
) -> None:
    """Track shape and tip in every frame of a recording; write the run folder.

    The folder holds run.mcap (open it in Foxglove with pipeline/logger/layout.json),
    results.csv (one row per frame and estimator), summary.json, config.toml and, written
    last, complete.json. One run per folder: a folder in use by another run, or holding a
    run or other files, is refused (--overwrite replaces it). Interrupted (Ctrl-C, SIGTERM),
    the run closes run.mcap and writes results.csv and summary.json of the finished frames
    ("status": "partial"), exit code 130 (SIGINT) or 143 (SIGTERM); killed (SIGKILL), it
    leaves run.mcap.part, which `cathtrack recover` salvages.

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
    try:
        summary = run_recording(
            source, out, cfg, progress=not quiet, overwrite=overwrite, threads=threads
        )
    except (KeyboardInterrupt, SystemExit) as e:
        code = 130 if isinstance(e, KeyboardInterrupt) else e.code
        if not isinstance(code, int) or code < 128:
            raise
        _leaving_on_signal()
        _print_interrupted(out, code)
        raise typer.Exit(code) from None
    from pipeline.run import vision_threads

    _print_summary(summary, out, vision_threads(cfg, threads))
    if summary["frames"] and not summary["processed"]:
        raise typer.Exit(1)  # nothing tracked: a script must not take this for success


def _leaving_on_signal() -> None:
    """Ignore further SIGINT/SIGTERM: the run's files are written and we are leaving, so a
    second Ctrl-C must not break the interpreter's exit (atexit finalizers) with a traceback."""
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _print_interrupted(out: Path, code: int) -> None:
    """One line on stderr: how far the interrupted run got (its partial summary.json)."""
    import json
    import signal

    from rich.console import Console

    try:
        s = json.loads((out / "summary.json").read_text())
        done = f"{s['frames_done']} of {s['frames']} frames kept"
        status = s["status"]
    except (OSError, ValueError, KeyError):
        done, status = "no frame finished", "partial"
    try:
        name = signal.Signals(code - 128).name
    except ValueError:
        name = f"exit {code}"
    if status == "complete":  # the signal came as the run was closing: nothing lost
        line = f"interrupted ({name}) after the run completed -> {esc(out)}"
    else:
        line = (
            f'interrupted ({name}): partial run, {done} -> {esc(out)} (summary.json says "partial")'
        )
    Console(stderr=True, highlight=False, soft_wrap=True).print(line)


def _print_summary(summary: dict, out: Path, threads: int = 1) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    n_drop = len(summary["dropped"])
    console.print(
        f"[bold]{esc(summary['recording'])}[/]: {summary['processed']}/{summary['frames']} frames "
        f"tracked, {n_drop} dropped -> {esc(out)}"
    )
    for d in summary["dropped"][:5]:
        console.print(f"  dropped frame {d['frame']}: {esc(d['reason'])}")
    q = summary.get("quality")
    if q:
        console.print(f"quality: {q['ok']} ok, {q['degraded']} degraded, {q['suspect']} suspect")
        for f in q["flagged"][:5]:
            console.print(f"  {f['quality']} frame {f['frame']}: {esc(f['reason'])}")
    if summary["tip_error"]:
        t = Table(title="tip error against truth (mm)")
        for col in ("estimator", "n", "mean", "std", "RMS", "max"):
            t.add_column(col, justify="right")
        for name, e in summary["tip_error"].items():
            t.add_row(
                esc(name),
                str(e["n"]),
                *(f"{e[k]:.3f}" for k in ("mean_mm", "std_mm", "rms_mm", "max_mm")),
            )
        console.print(t)
    if summary["timings"]:
        stages = ", ".join(
            f"{esc(k)} {v['median_ms']:.1f} ms" for k, v in summary["timings"].items()
        )
        console.print(f"median time per frame: {stages}")
        if threads > 1:  # wall times: a stage's includes sharing the cores with the others
            console.print(
                f"  (wall time of each stage on {threads} vision threads sharing the cores; "
                "one core's figures: benchmarks/pipeline.py)"
            )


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
    config: Path | None = typer.Option(
        None, "--config", "-c", help="config TOML (default: built-in)"
    ),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
    image_topic: list[str] = _IMAGE_TOPIC_OPT,
    field_topic: str | None = _FIELD_TOPIC_OPT,
    rig: Path | None = _RIG_OPT,
    catheter: Path | None = _CATHETER_OPT,
) -> None:
    """Run many recordings on Dask; skip those already complete; write DIR/batch_summary.{csv,md}.

    Vision stages run in chunks of frames across workers, the stateful stages in frame order.
    Exit code 1 if any recording failed (the others still finish). Interrupted (Ctrl-C,
    SIGTERM) or killed, run the same command again: complete run folders are skipped, the
    others re-run from scratch (exit code 130 or 143 for the interrupted batch).

    Example: cathtrack batch recordings/sample runs/sims/* --out runs/batch --workers 2
    """
    from pipeline.batch import STATUS_FAILED, print_table, run_batch
    from pipeline.config import Config

    if scheduler and workers:
        typer.echo(
            "--workers is ignored with --scheduler (the cluster has its own workers)", err=True
        )
    sources = [_recording_source(r, image_topic, field_topic, rig, catheter) for r in recordings]
    try:
        outcomes = run_batch(
            [s if not isinstance(s, Path) else str(s) for s in sources],
            out,
            Config.load(config),
            scheduler=scheduler,
            workers=workers,
            chunk=chunk,
            progress=not quiet,
        )
    except (KeyboardInterrupt, SystemExit) as e:
        code = 130 if isinstance(e, KeyboardInterrupt) else e.code
        if not isinstance(code, int) or code < 128:
            raise
        _leaving_on_signal()
        typer.echo(
            f"batch interrupted: {out / 'batch_summary.md'} lists what finished; "
            "run the same command again to resume",
            err=True,
        )
        raise typer.Exit(code) from None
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


@app.command("recover")
def recover_cmd(
    part: Path = typer.Argument(..., help="the run.mcap.part a killed run left"),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="MCAP to write (default: run.mcap beside the .part)"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing output"),
) -> None:
    """Salvage a killed run's MCAP: every complete message into a valid, indexed MCAP.

    A run closes its MCAP chunk as each frame finishes, so a SIGKILL loses at most the frame
    it was working on. The recovered file reads in Foxglove, `cathtrack replay` (the frames
    it kept) and every MCAP reader.

    Example: cathtrack recover runs/sample/run.mcap.part
    """
    from pipeline.recover import recover

    r = recover(part, out, overwrite=overwrite)
    how = f"cut at {r.stopped_by}" if r.truncated else "the file was complete"
    typer.echo(
        f"recovered {r.messages} messages of {r.frames} frames on {r.channels} channels "
        f"({r.metadata} metadata, {r.attachments} attachments; {how}) -> {r.out}"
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
