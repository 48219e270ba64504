"""Cameras paired by time: mutual nearest neighbours within a tolerance.

Two free-running (or software-triggered) cameras deliver frames whose time stamps differ by
jitter, and either may drop a frame. A frame of the reference camera (the first one given)
and a frame of another camera form a pair when each is the other's nearest frame in time and
they are at most ``tolerance_ns`` apart. Mutual nearest neighbours never pair two frames that
have a better partner, so a dropped frame leaves its partner unpaired instead of shifting the
whole sequence by one (pairing the partner with the *next* frame would put two different
catheter shapes into one carving). With more than two cameras a frame set is kept when the
reference frame has such a partner in every other camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Unpaired:
    """A frame that is in no pair, and why."""

    camera: str
    index: int  # position in that camera's time-sorted frames
    t_ns: int
    reason: str


@dataclass
class Pairing:
    """``indices[camera][k]`` is the frame of ``camera`` in frame set k (sets in time order)."""

    cameras: list[str]
    indices: dict[str, np.ndarray]
    t_ns: np.ndarray  # (P,) the set's time: the mean of its cameras' times, rounded to 1 ns
    tolerance_ns: int
    unpaired: list[Unpaired] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


def default_tolerance_ns(times_ns: dict[str, np.ndarray]) -> int:
    """Half the shortest camera's median frame period: a partner closer than this cannot be
    the neighbouring frame of a camera running at that rate."""
    periods = [float(np.median(np.diff(t))) for t in times_ns.values() if t.size >= 2]
    if not periods:
        raise ValueError(
            "cannot derive the pairing tolerance from single frames: give --pair-tolerance"
        )
    return max(1, round(min(periods) / 2))


def _nearest(sorted_t: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into ``sorted_t`` of the nearest value to each query (ties: the earlier one)."""
    j = np.searchsorted(sorted_t, query)
    lo = np.clip(j - 1, 0, sorted_t.size - 1)
    hi = np.clip(j, 0, sorted_t.size - 1)
    pick_hi = np.abs(sorted_t[hi] - query) < np.abs(query - sorted_t[lo])
    return np.where(pick_hi, hi, lo)


def _fmt_s(ns: int | float) -> str:
    return f"{ns / 1e9:.6f} s"


def pair_frames(times_ns: dict[str, np.ndarray], tolerance_ns: int | None = None) -> Pairing:
    """Pair the cameras' frames (``times_ns``: camera -> strictly increasing int64 times).

    The first camera is the reference. Example::

        p = pair_frames({"top": t_top, "side": t_side})   # tolerance: half a frame period
        for k in range(len(p)): top_i, side_i = p.indices["top"][k], p.indices["side"][k]
    """
    cams = list(times_ns)
    if len(cams) < 2:
        raise ValueError(f"pairing needs at least two cameras, got {cams}")
    for cam, t in times_ns.items():
        t = np.asarray(t)
        if t.ndim != 1 or t.size == 0:
            raise ValueError(f"camera {cam!r}: no frames")
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0])
            raise ValueError(
                f"camera {cam!r}: frame times must increase strictly "
                f"(frames {k} and {k + 1} are both at {_fmt_s(t[k + 1])})"
            )
    tol = default_tolerance_ns(times_ns) if tolerance_ns is None else int(tolerance_ns)
    if tol < 0:
        raise ValueError(f"the pairing tolerance must be >= 0, got {tol} ns")
    ref = cams[0]
    t_ref = np.asarray(times_ns[ref], np.int64)
    keep = np.ones(t_ref.size, bool)
    partner: dict[str, np.ndarray] = {}
    ok_by_cam: dict[str, np.ndarray] = {}
    why_ref: dict[int, str] = {}
    unpaired: list[Unpaired] = []
    for cam in cams[1:]:
        t_cam = np.asarray(times_ns[cam], np.int64)
        nn_of_ref = _nearest(t_cam, t_ref)  # nearest frame of cam for each reference frame
        nn_of_cam = _nearest(t_ref, t_cam)
        dt = np.abs(t_cam[nn_of_ref] - t_ref)
        mutual = nn_of_cam[nn_of_ref] == np.arange(t_ref.size)
        ok = mutual & (dt <= tol)
        for i in np.flatnonzero(~ok):
            j = int(nn_of_ref[i])
            if dt[i] > tol:
                why = (
                    f"no frame of {cam!r} within ±{_fmt_s(tol)} "
                    f"(nearest at {_fmt_s(t_cam[j] - t_ref[i])})"
                )
            else:
                why = (
                    f"its nearest frame of {cam!r} ({j}) is nearer to frame "
                    f"{int(nn_of_cam[j])} of {ref!r}"
                )
            why_ref.setdefault(int(i), why)
        keep &= ok
        partner[cam] = nn_of_ref
        ok_by_cam[cam] = ok
    sets = np.flatnonzero(keep)
    indices = {ref: sets.astype(np.int64)}
    for cam in cams[1:]:
        indices[cam] = partner[cam][sets].astype(np.int64)
    stacked = np.stack([np.asarray(times_ns[c], np.int64)[indices[c]] for c in cams])
    # the mean of int64 ns as exact integer arithmetic (float64 loses ns beyond ~104 days)
    t_set = (stacked.sum(axis=0) + len(cams) // 2) // len(cams)
    for i in np.flatnonzero(~keep):
        reason = why_ref.get(int(i), "a partner of another camera is missing")
        unpaired.append(Unpaired(ref, int(i), int(t_ref[i]), reason))
    for cam in cams[1:]:
        t_cam = np.asarray(times_ns[cam], np.int64)
        used = np.zeros(t_cam.size, bool)
        used[indices[cam]] = True
        # reference frames that lost their set only through a third camera
        lost = {int(partner[cam][i]): int(i) for i in np.flatnonzero(~keep & ok_by_cam[cam])}
        nn_of_cam = _nearest(t_ref, t_cam)
        for j in np.flatnonzero(~used):
            i = int(nn_of_cam[j])
            d = int(t_ref[i] - t_cam[j])
            if j in lost:
                reason = f"its partner {lost[int(j)]} of {ref!r} has no partner in another camera"
            elif abs(d) > tol:
                reason = f"no frame of {ref!r} within ±{_fmt_s(tol)} (nearest at {_fmt_s(d)})"
            else:
                reason = f"its nearest frame of {ref!r} ({i}) has a nearer frame of {cam!r}"
            unpaired.append(Unpaired(cam, int(j), int(t_cam[j]), reason))
    unpaired.sort(key=lambda u: (u.t_ns, cams.index(u.camera)))
    return Pairing(cams, indices, t_set.astype(np.int64), tol, unpaired)
