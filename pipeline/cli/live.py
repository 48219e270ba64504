"""`cathtrack live`: cameras and field in, the tip out (pipeline/live)."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.cli.app import _cam_map, app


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
        cams = _cam_map(inputs, "--input")
        if not cams or rig is None or catheter is None:
            raise ValueError(f"--source {source} needs --input CAMERA=..., --rig and --catheter")
        setup = setup_from_files(
            rig, catheter, _cam_map(background, "--background"), list(cams), frame_rate_hz or 30.0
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
