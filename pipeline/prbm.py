"""Pseudo-rigid-body model (PRBM) of a magnetically tipped catheter (thesis §2.8, Greigarn and
Cavusoglu, ICRA 2015).

The catheter is the chain of :mod:`pipeline.kinematics` (2-DOF bending joints, angles
``theta`` (n, 2)). Loads, all in world coordinates and constant during one solve:

* the magnetic torque ``m x B`` of the tip dipole ``m = dipole_Am2 * z_tip`` (thesis eq. 2.32:
  the thesis writes the field in the tip's body frame; ``tau = J_b^T W_b`` with
  ``W_b = (0, R_tip^T (m x B))`` equals the spatial form used here);
* the magnet's weight and the body's distributed weight, lumped per rigid link at the mass
  centre of the part of the catheter that the link stands for;
* an optional gradient force on the magnet (at the magnet centre), an optional tip force and an
  optional constant tip moment (used by the closed-form tests; a constant moment is not
  conservative in 3-D, so with it the solver falls back to a residual merit function).

Joint torques ``tau = J^T W`` (eq. 2.32-2.34) and static equilibrium (eq. 2.7 linear, eq. 2.36
and appendix .2.14 cubic)::

    r(theta) = K1 * theta + K3 * theta**3 - tau(theta) = 0

Every load except the constant moment has a potential (``-m.B``, ``-f.c``), so ``r`` is the
gradient of the total potential energy ``U`` and its Jacobian ``A = dr/dtheta`` is the Hessian
of ``U``, given here in closed form: for revolute axes ``w_k`` through ``p_k`` and the loads
distal to joint ``J(j)``, ``S_j = sum_b (c_b - p_j) f_b^T + m B^T``::

    dtau_k/dtheta_j = w_k^T S_j w_j - (w_k . w_j) trace(S_j)        (j >= k, and symmetric)

The solver is Newton's method on ``r`` with this Jacobian (a Levenberg shift when ``A`` is not
positive definite, backtracking on ``U``), warm-started from the previous frame; the solution is
``stable`` when ``A`` (the Hessian of ``U``) is positive definite (Cholesky succeeds).

Placements and stiffness. The flexible body (length ``L_b = length - magnet_length``) is cut into
``n`` segments of length ``l``; joint ``i`` stands for segment ``i``:

* ``start`` (the thesis'): ``n`` equal links over the whole catheter, each joint at its link's
  start (the first at the base clamp);
* ``mid``: each joint at the middle of its segment: a straight stub ``l/2`` before joint 0 and a
  last link ``l/2 + magnet_length`` (the midpoint rule; second order in ``1/n``);
* ``howell``: each joint at ``(1 - gamma) l`` into its segment, Howell's characteristic radius
  ``gamma = 0.85`` (Howell, Compliant Mechanisms, 2001).

Stiffness comes either from a given compliance (identified, or the thesis' initial values) or
from physics: ``1/K_i = integral over segment i of ds / EI(s)`` (``K = EI/l`` for uniform EI,
the discrete form of eq. 2.6 with one spring per segment), and with the catheter's stiffening
law ``M = EI kappa (1 + c kappa^2)`` the cubic term ``K3 = K1 c / l^2`` (``theta ~ kappa l``).

Note on the thesis' numbers: eq. 2.35 computes ``pinv(theta) * J^T W = tau / theta``, i.e. a
stiffness in N·m/rad, although the thesis calls it compliance and writes rad/(N·m). Values such
as eq. 3.2 are therefore used here as stiffness ``K1`` (N·m/rad).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numba import njit

from pipeline import kinematics as kin
from pipeline.types import Catheter, PrbmEstimate

Placement = Literal["start", "mid", "howell"]

HOWELL_GAMMA = 0.85
# Thesis eq. 3.2: the initial per-joint, per-axis values of the 3-joint model (ModelG), which
# are stiffness in N·m/rad (see the module docstring).
THESIS_INITIAL_STIFFNESS_Nm_per_rad = np.array(
    [[0.0076, 0.008], [0.0011, 0.0011], [0.0022, 0.0022]]
)


@dataclass(frozen=True)
class Stiffness:
    """Joint stiffness per joint and axis: ``tau = K1 theta + K3 theta^3`` (eq. 2.7, 2.36)."""

    linear_Nm_per_rad: np.ndarray  # (n, 2)
    cubic_Nm_per_rad3: np.ndarray  # (n, 2)


def _flat(a) -> np.ndarray:
    """(n, 2) per joint and axis as the kernels' (2n,) contiguous float64."""
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1))


# ----------------------------------------------------------------------------------------------
# Compiled kernels (numba): one call evaluates the kinematics, the loads, the residual and its
# Jacobian with no per-joint Python overhead. Their parameters come in two bundles (namedtuples
# of arrays and scalars, which numba takes as arguments): the chain, fixed per model, and the
# loads of one solve.


class _Chain(NamedTuple):
    """A model as the kernels take it: geometry, lumped weights, dipole, stiffness."""

    lengths: np.ndarray  # (n,) link lengths, m
    base_off: float  # base clamp to joint 0 along the base's z, m
    load_link: np.ndarray  # (k,) int64: the link each lumped weight is on
    load_off: np.ndarray  # (k,) its offset along that link, m
    load_mass: np.ndarray  # (k,) its mass, kg
    mag_link: int  # the link of the magnet centre (dipole and gradient force)
    mag_off: float  # its offset along that link, m
    mu: float  # dipole moment, A m^2
    K1: np.ndarray  # (2n,) linear stiffness per joint and axis, N m/rad
    K3: np.ndarray  # (2n,) cubic stiffness, N m/rad^3


class _Loads(NamedTuple):
    """What acts on the chain in one solve (world frame)."""

    R0: np.ndarray  # (3, 3) base orientation (T_world_base)
    p0: np.ndarray  # (3,) base position, m
    g: np.ndarray  # (3,) gravity, m/s^2
    B: np.ndarray  # (3,) field at the magnet, T
    Fgrad: np.ndarray  # (3,) gradient force at the magnet centre, N
    Ftip: np.ndarray  # (3,) force at the tip, N
    Mtip: np.ndarray  # (3,) constant moment at the tip, N m


@njit(cache=True, nogil=True)
def _evaluate(th, chain, loads, r, A, want_A, out_jp):
    """Residual ``r`` (2n,), its Jacobian ``A`` (2n, 2n) if ``want_A``, the joints ``out_jp``
    (n+1, 3) at ``th`` (2n,); returns the potential energy U (module docstring)."""
    lengths, base_off, ll, lo, lm, mag_link, mag_off, mu, K1, K3 = chain
    R0, p0, g, B, Fgrad, Ftip, Mtip = loads
    n = lengths.shape[0]
    m2 = 2 * n
    ax = np.empty((m2, 3))
    LR = np.empty((n, 3, 3))
    R = R0.copy()
    p = p0 + base_off * R0[:, 2]
    for i in range(n):
        out_jp[i, :] = p
        ax[2 * i, :] = R[:, 0]
        ca = np.cos(th[2 * i])
        sa = np.sin(th[2 * i])
        for q in range(3):  # R @ Rx(a)
            c1 = R[q, 1]
            c2 = R[q, 2]
            R[q, 1] = ca * c1 + sa * c2
            R[q, 2] = -sa * c1 + ca * c2
        ax[2 * i + 1, :] = R[:, 1]
        cb = np.cos(th[2 * i + 1])
        sb = np.sin(th[2 * i + 1])
        for q in range(3):  # R @ Ry(b)
            c0 = R[q, 0]
            c2 = R[q, 2]
            R[q, 0] = cb * c0 - sb * c2
            R[q, 2] = sb * c0 + cb * c2
        LR[i] = R
        p = p + lengths[i] * R[:, 2]
    out_jp[n, :] = p
    # Loads per link: force sum, sum of c x f, sum of c f^T.
    Fl = np.zeros((n + 1, 3))
    Ml = np.zeros((n + 1, 3))
    Sl = np.zeros((n + 1, 3, 3))
    U = 0.0
    nl = ll.shape[0]
    for b in range(nl + 2):
        if b < nl:
            i = ll[b]
            off = lo[b]
            f = lm[b] * g
        elif b == nl:
            i = mag_link
            off = mag_off
            f = Fgrad
        else:
            i = n - 1
            off = lengths[n - 1]
            f = Ftip
        c = out_jp[i] + off * LR[i, :, 2]
        Fl[i] += f
        Ml[i, 0] += c[1] * f[2] - c[2] * f[1]
        Ml[i, 1] += c[2] * f[0] - c[0] * f[2]
        Ml[i, 2] += c[0] * f[1] - c[1] * f[0]
        for a in range(3):
            for e in range(3):
                Sl[i, a, e] += c[a] * f[e]
        U -= c[0] * f[0] + c[1] * f[1] + c[2] * f[2]
    m = mu * R[:, 2]
    U -= m[0] * B[0] + m[1] * B[1] + m[2] * B[2]
    couple = np.empty(3)
    couple[0] = m[1] * B[2] - m[2] * B[1] + Mtip[0]
    couple[1] = m[2] * B[0] - m[0] * B[2] + Mtip[1]
    couple[2] = m[0] * B[1] - m[1] * B[0] + Mtip[2]
    # Cumulative from the tip: everything on links >= i is distal to joint i.
    for i in range(n - 2, -1, -1):
        Fl[i] += Fl[i + 1]
        Ml[i] += Ml[i + 1]
        Sl[i] += Sl[i + 1]
    Sj = np.empty((n, 3, 3))
    trS = np.empty(n)
    for i in range(n):
        pj = out_jp[i]
        F = Fl[i]
        Q0 = Ml[i, 0] + couple[0] - (pj[1] * F[2] - pj[2] * F[1])
        Q1 = Ml[i, 1] + couple[1] - (pj[2] * F[0] - pj[0] * F[2])
        Q2 = Ml[i, 2] + couple[2] - (pj[0] * F[1] - pj[1] * F[0])
        for a in range(3):
            for e in range(3):
                Sj[i, a, e] = Sl[i, a, e] - pj[a] * F[e] + m[a] * B[e]
        trS[i] = Sj[i, 0, 0] + Sj[i, 1, 1] + Sj[i, 2, 2]
        for k in (2 * i, 2 * i + 1):
            t = th[k]
            tau = ax[k, 0] * Q0 + ax[k, 1] * Q1 + ax[k, 2] * Q2
            r[k] = K1[k] * t + K3[k] * t * t * t - tau
            U += 0.5 * K1[k] * t * t + 0.25 * K3[k] * t * t * t * t
    if want_A:
        for k in range(m2):
            wk = ax[k]
            for j in range(k, m2):
                wj = ax[j]
                S = Sj[j // 2]
                h = 0.0
                for a in range(3):
                    h += wk[a] * (S[a, 0] * wj[0] + S[a, 1] * wj[1] + S[a, 2] * wj[2])
                h -= (wk[0] * wj[0] + wk[1] * wj[1] + wk[2] * wj[2]) * trS[j // 2]
                A[k, j] = -h
                A[j, k] = -h
            A[k, k] += K1[k] + 3.0 * K3[k] * th[k] * th[k]
        # A constant moment turns with no axis: d(w_k . M)/dtheta_j = (w_j x w_k) . M, j < k.
        if Mtip[0] != 0.0 or Mtip[1] != 0.0 or Mtip[2] != 0.0:
            for k in range(m2):
                wk = ax[k]
                for j in range(k):
                    wj = ax[j]
                    cx = wj[1] * wk[2] - wj[2] * wk[1]
                    cy = wj[2] * wk[0] - wj[0] * wk[2]
                    cz = wj[0] * wk[1] - wj[1] * wk[0]
                    A[k, j] -= cx * Mtip[0] + cy * Mtip[1] + cz * Mtip[2]
    return U


@njit(cache=True, nogil=True)
def _tip_rotation(th, R0):
    """World orientation of the last link (the same recursion as :func:`_evaluate`)."""
    R = R0.copy()
    for i in range(th.shape[0] // 2):
        ca = np.cos(th[2 * i])
        sa = np.sin(th[2 * i])
        cb = np.cos(th[2 * i + 1])
        sb = np.sin(th[2 * i + 1])
        for q in range(3):
            c1 = R[q, 1]
            c2 = R[q, 2]
            R[q, 1] = ca * c1 + sa * c2
            R[q, 2] = -sa * c1 + ca * c2
            c0 = R[q, 0]
            c2 = R[q, 2]
            R[q, 0] = cb * c0 - sb * c2
            R[q, 2] = sb * c0 + cb * c2
    return R


@njit(cache=True, nogil=True)
def _cholesky_solve(A, b, shift, x):
    """Solve (A + shift I) x = b by Cholesky; False when the matrix is not positive definite."""
    m = A.shape[0]
    Lc = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = A[i, j] + (shift if i == j else 0.0)
            for q in range(j):
                s -= Lc[i, q] * Lc[j, q]
            if i == j:
                if s <= 0.0:
                    return False
                Lc[i, i] = np.sqrt(s)
            else:
                Lc[i, j] = s / Lc[j, j]
    y = np.empty(m)
    for i in range(m):
        s = b[i]
        for q in range(i):
            s -= Lc[i, q] * y[q]
        y[i] = s / Lc[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for q in range(i + 1, m):
            s -= Lc[q, i] * x[q]
        x[i] = s / Lc[i, i]
    return True


@njit(cache=True, nogil=True)
def _newton(th0, chain, loads, rtol, max_iter, out_jp):
    """Newton's method on the residual from ``th0``: ``(theta, iterations, converged, stable)``."""
    K1 = chain.K1
    Mtip = loads.Mtip
    m2 = th0.shape[0]
    th = th0.copy()
    r = np.empty(m2)
    A = np.empty((m2, m2))
    conservative = Mtip[0] == 0.0 and Mtip[1] == 0.0 and Mtip[2] == 0.0
    delta = np.empty(m2)
    r_new = np.empty(m2)
    A_dummy = np.empty((1, 1))
    th_new = np.empty(m2)
    U = _evaluate(th, chain, loads, r, A, True, out_jp)
    kscale = 0.0
    for k in range(m2):
        kscale = max(kscale, abs(K1[k]))
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        rmax = 0.0
        for k in range(m2):
            rmax = max(rmax, abs(r[k]))
        if rmax <= rtol * kscale:
            converged = True
            it -= 1
            break
        neg_r = -r
        if conservative:
            # Newton on the Hessian; a Levenberg shift makes the step a descent direction of U
            # when the Hessian is indefinite (away from a stable branch).
            shift = 0.0
            while not _cholesky_solve(A, neg_r, shift, delta):
                shift = max(1e-3 * kscale, 10.0 * shift)
        else:
            delta[:] = np.linalg.solve(A, neg_r)
        rr = 0.0
        slope = 0.0
        for k in range(m2):
            rr += r[k] * r[k]
            slope += r[k] * delta[k]
        alpha = 1.0
        accepted = False
        for _ in range(30):
            th_new[:] = th + alpha * delta
            U_new = _evaluate(th_new, chain, loads, r_new, A_dummy, False, out_jp)
            rr_new = 0.0
            for k in range(m2):
                rr_new += r_new[k] * r_new[k]
            if (conservative and U_new <= U + 1e-4 * alpha * slope) or rr_new <= (
                1.0 - 1e-4 * alpha
            ) * rr:
                accepted = True
                break
            alpha *= 0.5
        th[:] = th_new
        U = _evaluate(th, chain, loads, r, A, True, out_jp)
        step = 0.0
        for k in range(m2):
            step = max(step, abs(alpha * delta[k]))
        if not accepted or step < 1e-15:
            rmax = 0.0
            for k in range(m2):
                rmax = max(rmax, abs(r[k]))
            converged = rmax <= 1e3 * rtol * kscale
            break
    if not converged:
        rmax = 0.0
        for k in range(m2):
            rmax = max(rmax, abs(r[k]))
        converged = rmax <= 1e3 * rtol * kscale
    # Stability: the symmetric part of A (the Hessian of U when conservative) positive definite.
    As = 0.5 * (A + A.T)
    stable = _cholesky_solve(As, r, 0.0, delta)
    return th, it, converged, stable


@njit(cache=True, nogil=True)
def _sequence(th0, chain, loads, Bs, Fgrads, rtol, max_iter, out_theta, out_tip, out_ok):
    """Frames in order, each Newton solve warm-started from the previous frame's solution;
    frame f has the field ``Bs[f]`` and gradient force ``Fgrads[f]``, the rest of ``loads``."""
    n = chain.lengths.shape[0]
    jp = np.empty((n + 1, 3))
    th = th0.copy()
    for f in range(Bs.shape[0]):
        frame = _Loads(loads.R0, loads.p0, loads.g, Bs[f], Fgrads[f], loads.Ftip, loads.Mtip)
        th, _, conv, stable = _newton(th, chain, frame, rtol, max_iter, jp)
        out_theta[f] = th
        out_tip[f] = jp[n]
        out_ok[f] = conv and stable


# ----------------------------------------------------------------------------------------------


def _segment_compliance(catheter: Catheter, s0: float, s1: float, nodes: int = 8) -> float:
    """``integral_{s0}^{s1} ds / EI(s)`` (1/(N·m)) over the flexible body, by Gauss-Legendre."""
    s1 = min(s1, catheter.body_length_m)
    if s1 - s0 <= 1e-9 * catheter.length_m:  # rounding slivers count as rigid
        return 0.0
    x, w = np.polynomial.legendre.leggauss(nodes)
    s = 0.5 * (s1 - s0) * x + 0.5 * (s1 + s0)
    EI = catheter.EI_at(s)
    if np.any(~np.isfinite(EI)) or np.any(EI <= 0):
        raise ValueError(f"catheter EI must be positive and finite on [{s0:.4g}, {s1:.4g}] m")
    return float(0.5 * (s1 - s0) * np.sum(w / EI))


class Prbm:
    """A PRBM chain with its geometry, mass lumping and joint stiffness.

    Build it with :meth:`from_catheter`; solve frames with :meth:`solve`.
    """

    def __init__(
        self,
        link_lengths_m: np.ndarray,
        base_offset_m: float,
        stiffness: Stiffness,
        dipole_Am2: float,
        load_link: np.ndarray,
        load_offset_m: np.ndarray,
        load_mass_kg: np.ndarray,
        magnet_link: int,
        magnet_offset_m: float,
        placement: str = "custom",
        segment_length_m: float | None = None,
    ):
        self.link_lengths_m = np.ascontiguousarray(link_lengths_m, dtype=np.float64)
        self.n_links = int(self.link_lengths_m.shape[0])
        self.base_offset_m = float(base_offset_m)
        K1 = np.asarray(stiffness.linear_Nm_per_rad, dtype=np.float64)
        K3 = np.asarray(stiffness.cubic_Nm_per_rad3, dtype=np.float64)
        if K1.shape != (self.n_links, 2) or K3.shape != (self.n_links, 2):
            raise ValueError(
                f"stiffness must have shape ({self.n_links}, 2) per joint and axis, got {K1.shape} and {K3.shape}"
            )
        if not np.all(np.isfinite(K1)) or np.any(K1 <= 0):
            raise ValueError("linear joint stiffness must be positive and finite")
        self.stiffness = Stiffness(K1.copy(), K3.copy())
        self.dipole_Am2 = float(dipole_Am2)
        self._chain = _Chain(
            lengths=self.link_lengths_m,
            base_off=self.base_offset_m,
            load_link=np.ascontiguousarray(load_link, dtype=np.int64),
            load_off=np.ascontiguousarray(load_offset_m, dtype=np.float64),
            load_mass=np.ascontiguousarray(load_mass_kg, dtype=np.float64),
            mag_link=int(magnet_link),
            mag_off=float(magnet_offset_m),
            mu=self.dipole_Am2,
            K1=_flat(K1),
            K3=_flat(K3),
        )
        self.placement = placement
        self.segment_length_m = segment_length_m
        self._zero3 = np.zeros(3)
        self._jp = np.empty((self.n_links + 1, 3))

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_catheter(
        cls,
        catheter: Catheter,
        n_links: int,
        placement: Placement = "mid",
        compliance=None,
        gamma: float = HOWELL_GAMMA,
    ) -> Prbm:
        """Build the chain of ``n_links`` joints for ``catheter``.

        ``compliance``: ``None`` (stiffness from EI, see the module docstring), a :class:`Stiffness`,
        any object with ``linear_Nm_per_rad`` and ``cubic_Nm_per_rad3`` (n, 2) arrays (e.g. an
        identified :class:`pipeline.compliance.ComplianceModel`), or an (n, 2) array of linear
        stiffness in N·m/rad.
        """
        n = int(n_links)
        if n < 1:
            raise ValueError(f"n_links must be >= 1, got {n_links}")
        L, Lm, Lb = catheter.length_m, catheter.magnet_length_m, catheter.body_length_m
        if not (L > 0 and 0 <= Lm < L):
            raise ValueError(f"catheter length {L} m and magnet length {Lm} m are not consistent")
        if placement == "start":
            # The thesis' chain: n equal links over the whole catheter, joints at link starts.
            ell = L / n
            lengths = np.full(n, ell)
            base_off = 0.0
            seg = [(i * ell, (i + 1) * ell) for i in range(n)]
            starts = np.arange(n) * ell
        elif placement in ("mid", "howell"):
            ell = Lb / n
            frac = 0.5 if placement == "mid" else 1.0 - float(gamma)
            if not 0.0 <= frac < 1.0:
                raise ValueError(f"Howell gamma must be in (0, 1], got {gamma}")
            base_off = frac * ell
            lengths = np.full(n, ell)
            lengths[-1] = (1.0 - frac) * ell + Lm
            seg = [(i * ell, (i + 1) * ell) for i in range(n)]
            starts = base_off + np.arange(n) * ell
        else:
            raise ValueError(f"placement must be 'start', 'mid' or 'howell', got {placement!r}")

        if compliance is None:
            C = np.array([_segment_compliance(catheter, a, b) for a, b in seg])
            rigid = C <= 0
            if rigid.all():
                raise ValueError("every joint stands for a rigid part of the catheter")
            # A joint of the thesis' chain that falls inside the rigid magnet is locked: a
            # spring 1e4 times the stiffest flexible one (finite, so the Hessian stays usable).
            K = np.where(rigid, 0.0, 1.0 / np.where(rigid, 1.0, C))
            K[rigid] = 1e4 * K.max()
            K1 = np.repeat(K[:, None], 2, axis=1)
            seg_len = np.array([max(min(b, Lb) - a, 1e-12) for a, b in seg])
            K3 = np.where(
                rigid[:, None], 0.0, K1 * float(catheter.stiffening_m2) / seg_len[:, None] ** 2
            )
            stiff = Stiffness(K1, K3)
        elif isinstance(compliance, np.ndarray) or isinstance(compliance, (list, tuple)):
            K1 = np.asarray(compliance, dtype=np.float64)
            stiff = Stiffness(K1, np.zeros_like(K1))
        else:
            K1 = np.asarray(compliance.linear_Nm_per_rad, dtype=np.float64)
            K3 = getattr(compliance, "cubic_Nm_per_rad3", None)
            K3 = np.zeros_like(K1) if K3 is None else np.asarray(K3, dtype=np.float64)
            stiff = Stiffness(K1, K3)

        # Mass lumping: each link carries the catheter mass of the arc-length interval it spans
        # (body density on [0, L_b], the magnet on [L_b, L]) at that mass's centre.
        ends = starts + lengths
        links, offsets, masses = [], [], []
        rho = float(catheter.body_mass_per_m_kg)
        for i in range(n):
            a, b = starts[i], ends[i]
            mb_len = max(0.0, min(b, Lb) - a)
            parts = []
            if mb_len > 0 and rho > 0:
                parts.append((rho * mb_len, a + 0.5 * mb_len))
            if Lm > 0:
                ma, mbb = max(a, Lb), min(b, L)
                if mbb > ma:
                    parts.append((catheter.magnet_mass_kg * (mbb - ma) / Lm, 0.5 * (ma + mbb)))
            elif i == n - 1 and catheter.magnet_mass_kg > 0:
                parts.append((catheter.magnet_mass_kg, L))
            tot = sum(p[0] for p in parts)
            if tot > 0:
                links.append(i)
                offsets.append(sum(p[0] * p[1] for p in parts) / tot - a)
                masses.append(tot)
        # The dipole (and the gradient force) act at the magnet centre.
        s_mag = L - 0.5 * Lm
        mag_link = int(np.clip(np.searchsorted(ends, s_mag - 1e-15), 0, n - 1))
        return cls(
            lengths,
            base_off,
            stiff,
            catheter.dipole_Am2,
            np.array(links, dtype=np.int64),
            np.array(offsets),
            np.array(masses),
            mag_link,
            s_mag - starts[mag_link],
            placement=placement,
            segment_length_m=ell,
        )

    @property
    def lumped_loads(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The weights as point masses: ``(link index, offset along the link (m), mass (kg))``."""
        c = self._chain
        return c.load_link.copy(), c.load_off.copy(), c.load_mass.copy()

    @property
    def magnet_location(self) -> tuple[int, float]:
        """Where the dipole and the gradient force act: ``(link index, offset along it (m))``."""
        return self._chain.mag_link, self._chain.mag_off

    def with_stiffness(self, stiffness) -> Prbm:
        """The same chain with another stiffness (a :class:`Stiffness` or compatible object)."""
        K3 = getattr(stiffness, "cubic_Nm_per_rad3", None)
        K1 = np.asarray(stiffness.linear_Nm_per_rad, dtype=np.float64)
        stiff = Stiffness(K1, np.zeros_like(K1) if K3 is None else np.asarray(K3, dtype=np.float64))
        return Prbm(
            self.link_lengths_m,
            self.base_offset_m,
            stiff,
            self.dipole_Am2,
            *self.lumped_loads,
            *self.magnet_location,
            self.placement,
            self.segment_length_m,
        )

    # -- evaluation --------------------------------------------------------------------------
    def _kernel_chain(self, stiffness: Stiffness | None = None) -> _Chain:
        """The kernels' chain, with ``stiffness`` (any object with the two (n, 2) arrays) in
        place of the model's when given."""
        if stiffness is None:
            return self._chain
        return self._chain._replace(
            K1=_flat(stiffness.linear_Nm_per_rad), K3=_flat(stiffness.cubic_Nm_per_rad3)
        )

    def _loads(
        self,
        field_world_T,
        gravity_world,
        T_world_base,
        gradient_force_world_N=None,
        tip_force_world_N=None,
        tip_moment_world_Nm=None,
    ) -> _Loads:
        """The kernels' loads of one solve, checked (None: no such load)."""
        T = np.asarray(T_world_base, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_base must be 4x4, got {T.shape}")
        B = np.asarray(field_world_T, dtype=np.float64).reshape(3)
        g = np.asarray(gravity_world, dtype=np.float64).reshape(3)
        z = self._zero3
        Fg = (
            z
            if gradient_force_world_N is None
            else np.asarray(gradient_force_world_N, dtype=np.float64).reshape(3)
        )
        Ft = (
            z
            if tip_force_world_N is None
            else np.asarray(tip_force_world_N, dtype=np.float64).reshape(3)
        )
        Mt = (
            z
            if tip_moment_world_Nm is None
            else np.asarray(tip_moment_world_Nm, dtype=np.float64).reshape(3)
        )
        for name, v in (("field_world_T", B), ("gravity_world", g), ("gradient_force_world_N", Fg)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{name} is not finite: {v}")
        R0 = np.ascontiguousarray(T[:3, :3])
        p0 = np.ascontiguousarray(T[:3, 3])
        return _Loads(R0=R0, p0=p0, g=g, B=B, Fgrad=Fg, Ftip=Ft, Mtip=Mt)

    def residual(
        self,
        theta,
        field_world_T,
        gravity_world,
        T_world_base,
        gradient_force_world_N=None,
        tip_force_world_N=None,
        tip_moment_world_Nm=None,
        stiffness: Stiffness | None = None,
    ):
        """Equilibrium residual ``r = K1 theta + K3 theta^3 - J^T W`` (2n,), its Jacobian (2n, 2n)
        and the potential energy U (J). With ``stiffness=Stiffness(0, 0)``, ``-r`` is the joint
        torque ``tau = J^T W`` (2n,) and ``-A`` its derivative ``dtau/dtheta``."""
        th = np.ascontiguousarray(np.asarray(theta, dtype=np.float64).reshape(-1))
        if th.shape[0] != 2 * self.n_links:
            raise ValueError(
                f"theta must hold {self.n_links} joints x 2 angles, got {th.size} values"
            )
        loads = self._loads(
            field_world_T,
            gravity_world,
            T_world_base,
            gradient_force_world_N,
            tip_force_world_N,
            tip_moment_world_Nm,
        )
        r = np.empty(2 * self.n_links)
        A = np.empty((2 * self.n_links, 2 * self.n_links))
        jp = np.empty((self.n_links + 1, 3))
        U = _evaluate(th, self._kernel_chain(stiffness), loads, r, A, True, jp)
        return r, A, U

    def joint_torque(
        self, theta, field_world_T, gravity_world, T_world_base, gradient_force_world_N=None
    ):
        """Joint torques ``tau = J^T W`` (n, 2) N·m at ``theta`` and ``dtau/dtheta`` (2n, 2n)."""
        zero = Stiffness(np.zeros((self.n_links, 2)), np.zeros((self.n_links, 2)))
        r, A, _ = self.residual(
            theta,
            field_world_T,
            gravity_world,
            T_world_base,
            gradient_force_world_N,
            stiffness=zero,
        )
        return (-r).reshape(self.n_links, 2), -A

    def elastic_torque(self, theta) -> np.ndarray:
        """Spring torques ``K1 theta + K3 theta^3`` (n, 2) N·m."""
        th = np.asarray(theta, dtype=np.float64)
        K = self.stiffness
        return K.linear_Nm_per_rad * th + K.cubic_Nm_per_rad3 * th**3

    def joints(self, theta, T_world_base) -> np.ndarray:
        """Joint positions and tip (n+1, 3) in world coordinates."""
        return kin.joints_from_theta(theta, self.link_lengths_m, T_world_base, self.base_offset_m)

    def centerline(self, theta, T_world_base) -> np.ndarray:
        """The chain as a polyline from the base origin to the tip (n+2 or n+1 points)."""
        J = self.joints(theta, T_world_base)
        if self.base_offset_m > 0:
            return np.vstack([np.asarray(T_world_base, dtype=np.float64)[:3, 3], J])
        return J

    def tip_pose(self, theta, T_world_base) -> np.ndarray:
        return kin.tip_pose(theta, self.link_lengths_m, T_world_base, self.base_offset_m)

    def body_jacobian(self, theta) -> np.ndarray:
        """The tip's body Jacobian (6, 2n) (thesis eq. 2.27)."""
        return kin.body_jacobian(theta, self.link_lengths_m, self.base_offset_m)

    # -- solving -----------------------------------------------------------------------------
    def solve_theta(
        self,
        field_world_T,
        gravity_world,
        T_world_base,
        warm_start=None,
        gradient_force_world_N=None,
        tip_force_world_N=None,
        tip_moment_world_Nm=None,
        rtol: float = 1e-12,
        max_iter: int = 50,
        stiffness: Stiffness | None = None,
    ):
        """The equilibrium angles only: ``(theta (n, 2), iterations, converged, stable)``.

        ``stiffness`` overrides the model's for this call (used by observers that estimate it).
        """
        loads = self._loads(
            field_world_T,
            gravity_world,
            T_world_base,
            gradient_force_world_N,
            tip_force_world_N,
            tip_moment_world_Nm,
        )
        if warm_start is None:
            th0 = np.zeros(2 * self.n_links)
        else:
            th0 = np.ascontiguousarray(np.asarray(warm_start, dtype=np.float64).reshape(-1))
            if th0.shape[0] != 2 * self.n_links or not np.all(np.isfinite(th0)):
                raise ValueError(f"warm_start must be {self.n_links}x2 finite angles")
        chain = self._kernel_chain(stiffness)
        th, it, conv, stable = _newton(th0, chain, loads, rtol, max_iter, self._jp)
        return th.reshape(self.n_links, 2), int(it), bool(conv), bool(stable)

    def solve(
        self,
        field_world_T,
        gravity_world,
        T_world_base,
        warm_start=None,
        gradient_force_world_N=None,
        tip_force_world_N=None,
        tip_moment_world_Nm=None,
    ) -> PrbmEstimate:
        """Static equilibrium for one frame (thesis eq. 2.33 with eq. 2.7 or 2.36).

        ``warm_start``: the previous frame's ``theta`` (n, 2) or ``PrbmEstimate``.
        """
        if isinstance(warm_start, PrbmEstimate):
            warm_start = warm_start.theta
        theta, it, conv, stable = self.solve_theta(
            field_world_T,
            gravity_world,
            T_world_base,
            warm_start,
            gradient_force_world_N,
            tip_force_world_N,
            tip_moment_world_Nm,
        )
        # The kernel left the joints of the solution in self._jp; only the tip frame is added.
        joints = self._jp.copy()
        T_tip = np.eye(4)
        T_tip[:3, :3] = _tip_rotation(
            theta.reshape(-1),
            np.ascontiguousarray(np.asarray(T_world_base, dtype=np.float64)[:3, :3]),
        )
        T_tip[:3, 3] = joints[-1]
        return PrbmEstimate(
            theta=theta,
            tau=self.elastic_torque(theta),
            joints_world=joints,
            tip_world=joints[-1].copy(),
            T_world_tip=T_tip,
            converged=conv,
            stable=stable,
            iterations=it,
        )

    def solve_sequence(
        self,
        fields_world_T,
        gravity_world,
        T_world_base,
        gradient_forces_world_N=None,
        warm_start=None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve F frames in order, each warm-started from the previous one.

        Returns ``theta`` (F, n, 2), ``tip_world`` (F, 3) and ``converged & stable`` (F,) bool.
        """
        Bs = np.ascontiguousarray(np.asarray(fields_world_T, dtype=np.float64).reshape(-1, 3))
        F = Bs.shape[0]
        if not np.all(np.isfinite(Bs)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(Bs), axis=1))[0])
            raise ValueError(f"fields_world_T[{bad}] (0-based row of the sequence) is not finite")
        if gradient_forces_world_N is None:
            grads = np.zeros((F, 3))
        else:
            grads = np.ascontiguousarray(
                np.asarray(gradient_forces_world_N, dtype=np.float64).reshape(F, 3)
            )
        loads = self._loads(Bs[0], gravity_world, T_world_base)  # the field per frame: Bs
        if warm_start is None:
            th0 = np.zeros(2 * self.n_links)
        else:
            th0 = np.ascontiguousarray(np.asarray(warm_start, dtype=np.float64).reshape(-1))
        thetas = np.empty((F, 2 * self.n_links))
        tips = np.empty((F, 3))
        ok = np.empty(F, dtype=np.bool_)
        # One compiled loop over the frames (no per-frame Python overhead).
        _sequence(th0, self._chain, loads, Bs, grads, 1e-12, 50, thetas, tips, ok)
        return thetas.reshape(F, self.n_links, 2), tips, ok
