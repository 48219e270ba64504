"""`cathtrack validate prbm / vision / imaging`: the protocols against truth."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.cli.app import validate_app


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
