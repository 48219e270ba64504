"""The run report's plots (PNG, matplotlib's Agg canvas): pipeline/report.py draws them with
:func:`write_plots` and embeds them in report.html.

* tip error over time per estimator (log scale) and the per-axis signed error over time,
* the tip trajectory per estimator against truth in the x-y, x-z and y-z planes (mm),
* the median time per stage (ms) and the frame rate their sum implies.

Each estimator has one fixed colour in every plot (:data:`ESTIMATOR_COLORS`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.io import default_mode

if TYPE_CHECKING:
    from pipeline.report import RunData, Series

PLOTS = ("tip_error", "axis_error", "trajectory", "timings")  # the PNGs this module may write
DPI = 100


def _figure(
    w_in: float,
    h_in: float,
    *,
    left: float = 0.8,
    right: float = 0.25,
    bottom: float = 0.55,
    top: float = 0.45,
    hspace: float = 0.2,
    wspace: float = 0.2,
):
    """A figure of ``w_in`` x ``h_in`` inches whose axes leave the given margins (inches:
    room for tick labels, titles, a legend beside or below).

    Why fixed margins: matplotlib's constrained layout measured every tick label of every
    axis in extra draw passes, half the report's time (1.4 -> 0.8 s CPU for a 150-frame run's
    four plots); the margins here fit the labels these plots have.
    """
    # Figure + Agg canvas, not pyplot: no global backend switch or figure registry in the
    # caller's process (the run loop, a notebook, a Dask worker).
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in))
    fig.subplots_adjust(left=left / w_in, right=1 - right / w_in, bottom=bottom / h_in,
                        top=1 - top / h_in, hspace=hspace, wspace=wspace)  # fmt: skip
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=DPI)
        os.chmod(tmp, default_mode())  # mkstemp makes 0600; a report is for the whole lab
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# One colour per estimator, the same in every run and in pipeline/logger/layout.json: the
# Okabe-Ito palette (Okabe & Ito, "Color Universal Design", 2008), whose eight colours stay
# apart under protanopia, deuteranopia and tritanopia. The model estimators that used to share
# reds (prbm_identified, ekf) are vermillion and blue.
ESTIMATOR_COLORS = {
    "vision": "#56B4E9",  # sky blue
    "prbm_initial": "#999999",  # grey: the thesis' untuned baseline
    "prbm_physics": "#E69F00",  # orange
    "prbm_identified": "#D55E00",  # vermillion
    "prbm_cubic": "#CC79A7",  # reddish purple
    "luenberger": "#009E73",  # bluish green
    "ekf": "#0072B2",  # blue
    "bigmag_tracker": "#F0E442",  # yellow
}
_OTHER_COLORS = ("#000000", "#7F3C8D", "#11A579", "#3969AC", "#E73F74")  # unknown names


def _colors(names) -> dict[str, str]:
    others = iter(n for n in names if n not in ESTIMATOR_COLORS)
    out = {n: ESTIMATOR_COLORS[n] for n in names if n in ESTIMATOR_COLORS}
    out.update({n: _OTHER_COLORS[i % len(_OTHER_COLORS)] for i, n in enumerate(others)})
    return out


LONG_RUN = 300  # frames: beyond this, per-frame markers go and a running median is drawn


def _style(s: Series) -> str:
    # Markers show individual frames on short runs; on long ones they only cost render time.
    return ".-" if s.frame.size <= LONG_RUN else "-"


def _masked(s: Series, values: np.ndarray) -> np.ndarray:
    """Values with NaN where the estimator has none, so lines break at dropped frames."""
    v = np.array(values, dtype=np.float64, copy=True)
    v[~s.ok] = np.nan
    return v


def _median_window(n: int) -> int:
    return max(5, (n // 100) | 1)  # odd, ~1 % of the run


def _running_median(v: np.ndarray, window: int) -> np.ndarray:
    """Centred running median ignoring NaN (NaN where the window holds none)."""
    import warnings

    h = window // 2
    padded = np.concatenate([np.full(h, np.nan), v, np.full(h, np.nan)])
    view = np.lib.stride_tricks.sliding_window_view(padded, window)
    with warnings.catch_warnings():  # all-NaN windows (long drop-outs) stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(view, axis=1)


def _draw_order(run: RunData) -> list[str]:
    """Worst RMS first, so the best estimator is drawn on top; the legend keeps run order."""
    err = run.summary["tip_error"]

    def key(name):
        r = err.get(name, {}).get("rms_mm", np.nan)
        return -r if np.isfinite(r) else -np.inf

    return sorted(run.series, key=key)


def _legend(ax, run: RunData, **kw) -> None:
    handles, labels = ax.get_legend_handles_labels()
    rank = {n: i for i, n in enumerate(["truth", *run.series, "dropped frame"])}
    pairs = sorted(zip(labels, handles, strict=True), key=lambda p: rank.get(p[0], len(rank)))
    if pairs:
        ax.legend([h for _, h in pairs], [lab for lab, _ in pairs], fontsize="small", **kw)


def _time_label(ax) -> None:
    ax.set_xlabel("time since first frame (s)")


def _dropped_t_s(run: RunData) -> np.ndarray:
    """Times of the frames summary.json lists as dropped (from any estimator's rows)."""
    dropped = {int(d["frame"]) for d in run.summary["dropped"] if "frame" in d}
    t = {}
    for s in run.series.values():
        for f, ts in zip(s.frame, s.t_s, strict=True):
            if int(f) in dropped:
                t.setdefault(int(f), float(ts))
    return np.array(sorted(t.values()))


def _mark_dropped(ax, t_drop: np.ndarray, label: bool) -> None:
    # One artist for all drops (a rug on the x axis), cheap with hundreds of them.
    if t_drop.size:
        ax.plot(t_drop, np.zeros_like(t_drop), "|", color="k", ms=14, mew=1.5,
                transform=ax.get_xaxis_transform(), clip_on=False,
                label="dropped frame" if label else None)  # fmt: skip


def _series_over_time(ax, run: RunData, colors, values, *, log: bool, label: bool) -> bool:
    """Per-frame values of every estimator over time; on long runs faint per-frame lines under
    a running median. Returns whether a running median was drawn."""
    smoothed = False
    for name in _draw_order(run):
        s = run.series[name]
        v = _masked(s, values(s))
        if log:
            v[v <= 0] = np.nan
        if not np.any(np.isfinite(v)):
            continue
        lab = name if label else None
        if s.frame.size <= LONG_RUN:
            ax.plot(s.t_s, v, ".-", ms=3, lw=1, color=colors[name], label=lab)
            continue
        smoothed = True
        ax.plot(s.t_s, v, "-", lw=0.5, alpha=0.25, color=colors[name])
        ax.plot(s.t_s, _running_median(v, _median_window(s.frame.size)), "-", lw=1.6,
                color=colors[name], label=lab)  # fmt: skip
    return smoothed


def _smoothing_note(run: RunData, smoothed: bool) -> str:
    if not smoothed:
        return ""
    n = max(s.frame.size for s in run.series.values())
    return f"\n(lines: running median over {_median_window(n)} frames; faint: every frame)"


def _plot_tip_error(run: RunData, colors, path: Path) -> None:
    fig = _figure(9.0, 4.4, right=1.75, top=0.65)  # the legend beside; two title lines
    ax = fig.add_subplot()
    smoothed = _series_over_time(ax, run, colors, lambda s: s.err_mm, log=True, label=True)
    _mark_dropped(ax, _dropped_t_s(run), label=True)
    ax.set_yscale("log")
    ax.set_ylabel("tip error |tip - truth| (mm, log)")
    _time_label(ax)
    ax.set_title(f"{run.summary['recording']}: tip error against truth per estimator"
                 + _smoothing_note(run, smoothed))  # fmt: skip
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax, run, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _save(fig, path)


def _plot_axis_error(run: RunData, colors, path: Path) -> None:
    fig = _figure(9.0, 7.2, right=1.75, top=0.65, hspace=0.12)
    axes = fig.subplots(3, 1, sharex=True)
    t_drop = _dropped_t_s(run)
    smoothed = False
    for k, (ax, a) in enumerate(zip(axes, "xyz", strict=True)):
        smoothed |= _series_over_time(ax, run, colors, lambda s, k=k: s.err_xyz_mm[:, k],
                                      log=False, label=k == 0)  # fmt: skip
        ax.axhline(0.0, color="k", lw=0.8)
        _mark_dropped(ax, t_drop, label=k == 0)
        ax.set_ylabel(f"{a} error (mm)")
        ax.grid(True, alpha=0.3)
    _time_label(axes[-1])
    axes[0].set_title(f"{run.summary['recording']}: signed tip error per world axis (tip - truth)"
                      + _smoothing_note(run, smoothed))  # fmt: skip
    _legend(axes[0], run, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _save(fig, path)


def _plot_trajectory(run: RunData, colors, path: Path) -> None:
    fig = _figure(13.0, 4.8, left=0.7, right=0.2, bottom=1.1, top=0.75, wspace=0.3)
    axes = fig.subplots(1, 3)
    planes = ((0, 1), (0, 2), (1, 2))
    order = _draw_order(run)
    for ax, (i, j) in zip(axes, planes, strict=True):
        for z, name in enumerate(order):
            s = run.series[name]
            p = np.where(s.ok[:, None], s.tip_mm, np.nan)
            if np.any(np.isfinite(p)):
                ax.plot(p[:, i], p[:, j], _style(s), ms=2.5, lw=0.9, color=colors[name],
                        label=name, zorder=2 + z)  # fmt: skip
        if run.has_truth:  # on top: the reference every estimate is read against
            ax.plot(run.truth_mm[:, i], run.truth_mm[:, j], "--", color="k", lw=1.3,
                    label="truth", zorder=3 + len(order))  # fmt: skip
        ax.set_xlabel(f"{'xyz'[i]} (mm)")
        ax.set_ylabel(f"{'xyz'[j]} (mm)")
        ax.set_title(f"{'xyz'[i]}-{'xyz'[j]} plane")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    rank = {n: i for i, n in enumerate(["truth", *run.series])}
    pairs = sorted(zip(labels, handles, strict=True), key=lambda p: rank.get(p[0], len(rank)))
    if pairs:
        fig.legend([h for _, h in pairs], [lab for lab, _ in pairs], loc="lower center",
                   bbox_to_anchor=(0.5, 0.01), ncol=min(len(pairs), 8), fontsize="small")  # fmt: skip
    what = "per estimator vs truth" if run.has_truth else "per estimator (no truth)"
    fig.suptitle(f"{run.summary['recording']}: tip trajectory in the world frame, {what}")
    _save(fig, path)


def _plot_timings(run: RunData, path: Path) -> None:
    from pipeline.report import implied_rate_hz, stage_rows

    rows = stage_rows(run.summary)
    fig = _figure(8.0, 0.6 + 0.5 * len(rows) + 0.8, left=1.2, right=0.3, top=0.4)
    ax = fig.add_subplot()
    y = np.arange(len(rows))
    med = np.array([r["median_ms"] for r in rows])
    ax.barh(y, med, color="tab:blue")
    for yi, m in zip(y, med, strict=True):
        ax.text(m, yi, f" {m:.1f} ms", va="center", fontsize="small")
    ax.set_yticks(y, [r["stage"] for r in rows])
    ax.invert_yaxis()  # pipeline order top to bottom
    ax.set_xlim(0, med.max() * 1.25 if med.size and med.max() > 0 else 1.0)
    ax.set_xlabel("median time per frame (ms)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title(
        f"{run.summary['recording']}: median per stage, sum {med.sum():.1f} ms per frame -> {implied_rate_hz(run.summary):.1f} frames/s"
    )
    _save(fig, path)


def write_plots(run: RunData, plot_dir: Path) -> list[str]:
    """Draw the run's plots into ``plot_dir``; returns the names of those drawn (of :data:`PLOTS`)."""
    plot_dir.mkdir(parents=True, exist_ok=True)
    colors = _colors(run.series)
    has_error = any(np.any(np.isfinite(_masked(s, s.err_mm))) for s in run.series.values())
    made = []
    if has_error:
        _plot_tip_error(run, colors, plot_dir / "tip_error.png")
        _plot_axis_error(run, colors, plot_dir / "axis_error.png")
        made += ["tip_error", "axis_error"]
    if run.series:
        _plot_trajectory(run, colors, plot_dir / "trajectory.png")
        made.append("trajectory")
    from pipeline.report import stage_rows

    if stage_rows(run.summary):
        _plot_timings(run, plot_dir / "timings.png")
        made.append("timings")
    # A previous report of this folder may have had plots this one has not (e.g. truth removed).
    for name in set(PLOTS) - set(made):
        (plot_dir / f"{name}.png").unlink(missing_ok=True)
    return made
