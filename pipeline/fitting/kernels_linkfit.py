"""The compiled kernel of the chain's terms from its joints (numba): the chain's residual against
the centerline, the links' lengths and directions, the joint angles (PRBM convention of
:mod:`pipeline.kinematics`), the triple curvatures and the tip parameters.

Why: :func:`~pipeline.fitting.linkfit.linkfit_from_centerline` on a tracked frame spent most of
its ~0.9 ms in some 60 small NumPy calls (norms, crosses, a Python loop of 3x3 rotations) on
six joints. Every expression here is the NumPy one's, operand for operand and in the same
order (no implicit fused multiply-adds: numba does not contract without fastmath; the one
product NumPy's BLAS fuses, ``R @ G``, is fused here explicitly), so the numbers are
the same bits; tests/fitting/test_kernels.py holds it to the NumPy path. Sums over more than
three terms (the residual's mean) are left to NumPy, whose pairwise summation a loop would not
reproduce.
``error_model="numpy"``: a division by zero (coinciding joints, which the caller then rejects)
gives IEEE inf/nan as NumPy does instead of raising ZeroDivisionError.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit
from numba.core import types
from numba.extending import intrinsic


@intrinsic
def _fma(typingctx, a, b, c):
    # a * b + c rounded once (LLVM's fma; Python 3.11's math has none): NumPy's 3x3 R @ G goes
    # to OpenBLAS' dgemm, whose kernel here accumulates each entry by fused multiply-adds
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True, nogil=True, error_model="numpy")
def _norm3(a0, a1, a2):
    # np.linalg.norm of a row: sqrt of the sequential sum of squares
    return math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)


@njit(cache=True, nogil=True, error_model="numpy")
def residual_terms_nb(J, C, u):
    """The squared distances (K,) of centerline samples C (K, 3) at arc lengths u (K,) from
    their link of the chain J (n+1, 3) (linkfit_from_centerline's model error)."""
    n = J.shape[0] - 1
    K = C.shape[0]
    S = u[K - 1]
    out = np.empty(K)
    for k in range(K):
        i = min(int(u[k] / S * n), n - 1)
        a0, a1, a2 = J[i, 0], J[i, 1], J[i, 2]
        b0, b1, b2 = J[i + 1, 0] - a0, J[i + 1, 1] - a1, J[i + 1, 2] - a2
        # np.einsum("ij,ij->i") over three terms sums in two SIMD lanes: (p0 + p2) + p1
        num = ((C[k, 0] - a0) * b0 + (C[k, 2] - a2) * b2) + (C[k, 1] - a1) * b1
        den = (b0 * b0 + b2 * b2) + b1 * b1
        t = num / den
        t = min(max(t, 0.0), 1.0)
        r0 = C[k, 0] - (a0 + t * b0)
        r1 = C[k, 1] - (a1 + t * b1)
        r2 = C[k, 2] - (a2 + t * b2)
        out[k] = r0 * r0 + r1 * r1 + r2 * r2
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def link_terms_nb(J):
    """Link lengths L (n,), directions (n, 3) and triple (Menger) curvatures (n-1,) of joints
    J (n+1, 3) (linkfit_from_joints; geometry.menger_curvature: collinear 0, degenerate nan)."""
    n = J.shape[0] - 1
    L = np.empty(n)
    dirs = np.empty((n, 3))
    for i in range(n):
        s0, s1, s2 = J[i + 1, 0] - J[i, 0], J[i + 1, 1] - J[i, 1], J[i + 1, 2] - J[i, 2]
        L[i] = _norm3(s0, s1, s2)
        dirs[i, 0], dirs[i, 1], dirs[i, 2] = s0 / L[i], s1 / L[i], s2 / L[i]
    m = max(n - 1, 0)
    k_tri = np.empty(m)
    for i in range(m):
        a, b, c = J[i], J[i + 1], J[i + 2]
        ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        bc0, bc1, bc2 = c[0] - b[0], c[1] - b[1], c[2] - b[2]
        ca0, ca1, ca2 = a[0] - c[0], a[1] - c[1], a[2] - c[2]
        # np.cross(ab, -ca)
        m0, m1, m2 = -ca0, -ca1, -ca2
        x0 = ab1 * m2 - ab2 * m1
        x1 = ab2 * m0 - ab0 * m2
        x2 = ab0 * m1 - ab1 * m0
        area2 = _norm3(x0, x1, x2)
        den = _norm3(ab0, ab1, ab2) * _norm3(bc0, bc1, bc2) * _norm3(ca0, ca1, ca2)
        k_tri[i] = 2.0 * area2 / den if den > 0 else np.nan
    return L, dirs, k_tri


@njit(cache=True, nogil=True, error_model="numpy")
def theta_nb(dirs, R0):
    """Joint angles (n, 2) of unit link directions (n, 3) from the base rotation R0 (3, 3):
    kinematics.theta_from_joints' loop (u = R^T d, theta_y = asin(u_x), theta_x =
    atan2(-u_y, u_z), R <- R Rx(theta_x) Ry(theta_y))."""
    n = dirs.shape[0]
    R = R0.copy()
    theta = np.empty((n, 2))
    G = np.empty((3, 3))
    for i in range(n):
        d0, d1, d2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        # NumPy's R.T @ d (gemv): the plain sequential sum, no fused multiply-add, added to
        # the zeroed output (0.0 + : a sum of -0.0 terms is +0.0, as BLAS gives it)
        u0 = 0.0 + ((R[0, 0] * d0 + R[1, 0] * d1) + R[2, 0] * d2)
        u1 = 0.0 + ((R[0, 1] * d0 + R[1, 1] * d1) + R[2, 1] * d2)
        u2 = 0.0 + ((R[0, 2] * d0 + R[1, 2] * d1) + R[2, 2] * d2)
        b = math.asin(min(max(u0, -1.0), 1.0))
        a = math.atan2(-u1, u2)
        theta[i, 0], theta[i, 1] = a, b
        cx, sx, cy, sy = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
        G[0, 0], G[0, 1], G[0, 2] = cy, 0.0, sy
        G[1, 0], G[1, 1], G[1, 2] = sx * sy, cx, -sx * cy
        G[2, 0], G[2, 1], G[2, 2] = -cx * sy, sx, cx * cy
        Rn = np.empty((3, 3))
        for r in range(3):
            for c in range(3):
                # NumPy's R @ G (OpenBLAS dgemm): fma(R2 G2, fma(R1 G1, R0 G0))
                Rn[r, c] = 0.0 + _fma(R[r, 2], G[2, c], _fma(R[r, 1], G[1, c], R[r, 0] * G[0, c]))
        R = Rn
    return theta


@njit(cache=True, nogil=True, error_model="numpy")
def tip_terms_nb(tip, o, R):
    """geometry.tip_parameters (x, d, alpha) of a tip (3,) about the axis through o (3,) along
        R[:, 2] (R: the base rotation): 1-D dots and norms are NumPy's (BLAS') plain sequential sums
    from +0.0, and
        np.mod(a, 2 pi) is fmod shifted into [0, 2 pi) (+0.0 for a multiple)."""
    z0, z1, z2 = R[0, 2], R[1, 2], R[2, 2]
    y0, y1, y2 = R[0, 1], R[1, 1], R[2, 1]
    v0, v1, v2 = tip[0] - o[0], tip[1] - o[1], tip[2] - o[2]
    x = 0.0 + ((v0 * z0 + v1 * z1) + v2 * z2)  # ddot: from +0.0, sequential
    w0, w1, w2 = v0 - x * z0, v1 - x * z1, v2 - x * z2
    d = math.sqrt((w0 * w0 + w1 * w1) + w2 * w2)
    c0, c1, c2 = z1 * y2 - z2 * y1, z2 * y0 - z0 * y2, z0 * y1 - z1 * y0  # np.cross(zb, yb)
    a = math.atan2(0.0 + ((w0 * c0 + w1 * c1) + w2 * c2), 0.0 + ((w0 * y0 + w1 * y1) + w2 * y2))
    tau = 2 * np.pi
    m = a  # fmod(a, 2 pi) is a itself: |atan2| <= pi
    if m != 0.0:
        if m < 0.0:
            m += tau
    else:
        m = 0.0
    return x, d, m


@njit(cache=True, nogil=True, error_model="numpy")
def joint_terms_nb(J, R, o):
    """:func:`link_terms_nb`, :func:`theta_nb` and :func:`tip_terms_nb` of joints J (n+1, 3)
    in one call (one dispatch instead of three and tip_parameters' seven NumPy calls)."""
    L, dirs, k_tri = link_terms_nb(J)
    ok = True
    for i in range(L.size):
        if not L[i] > 1e-12:
            ok = False
    theta = theta_nb(dirs, R) if ok else np.zeros((0, 2))
    x, d, a = tip_terms_nb(J[J.shape[0] - 1], o, R)
    return ok, L, dirs, k_tri, theta, x, d, a
