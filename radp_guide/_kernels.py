"""Compiled per-tick kernels of the safety layer (numba): one loop each where NumPy would make tens of small calls.

A control tick's safety filter works on a few hundred (arm point, obstacle) pairs in three variables: each NumPy
call costs a few microseconds of overhead for a microsecond of work, and the filter made about forty of them. These
kernels do the same arithmetic in one compiled loop (float64 throughout). They are compiled on first use and cached
on disk (``cache=True``: the compilation, about a second per kernel, is paid once per machine, not per process).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["barrier_rows", "violated", "point_gains", "warm_up"]


@numba.njit(cache=True, fastmath=False)
def barrier_rows(p0, jac, r, c, v, R, dt, margin, gamma, min_gain, free):  # pragma: no cover - compiled
    """The linearised CBF rows of every (protected point k, obstacle j) pair: ``A d >= b`` on the displacement d.

    Args (float64): p0 (B, K, 3) protected points (m); jac (B, K, 3, 3) their Jacobians w.r.t. the end-effector;
    r (B, K) their radii (m); c, v (b, M, 3) obstacle centres (m) and velocities (m/s), b in (1, B); R (b, M) radii
    (m); dt (s); margin (m); gamma in (0, 1]; min_gain (0: keep every row; else rows with ``||n^T J|| < min_gain``
    become ``0 . d >= free``).

    Returns: A (B, K * M, 3) and b (B, K * M) m, row ``k * M + j``:
    ``A = n^T J_k``, ``b = (1 - gamma) h_now + r_k + R_j + margin - ||p_k - c_j - v_j dt||`` with ``n`` the unit
    vector from the sphere one step later to the point and ``h_now = ||p_k - c_j|| - r_k - R_j - margin``.
    """
    B, K = p0.shape[0], p0.shape[1]
    M = c.shape[1]
    A = np.empty((B, K * M, 3))
    b = np.empty((B, K * M))
    for e in range(B):
        s = e if c.shape[0] > 1 else 0
        for k in range(K):
            for j in range(M):
                row = k * M + j
                gap = r[e, k] + R[s, j] + margin
                dx = p0[e, k, 0] - c[s, j, 0]
                dy = p0[e, k, 1] - c[s, j, 1]
                dz = p0[e, k, 2] - c[s, j, 2]
                h_now = np.sqrt(dx * dx + dy * dy + dz * dz) - gap
                rx = dx - v[s, j, 0] * dt
                ry = dy - v[s, j, 1] * dt
                rz = dz - v[s, j, 2] * dt
                dist = max(np.sqrt(rx * rx + ry * ry + rz * rz), 1e-9)
                nx, ny, nz = rx / dist, ry / dist, rz / dist
                a0 = nx * jac[e, k, 0, 0] + ny * jac[e, k, 1, 0] + nz * jac[e, k, 2, 0]
                a1 = nx * jac[e, k, 0, 1] + ny * jac[e, k, 1, 1] + nz * jac[e, k, 2, 1]
                a2 = nx * jac[e, k, 0, 2] + ny * jac[e, k, 1, 2] + nz * jac[e, k, 2, 2]
                bound = (1.0 - gamma) * h_now + gap - dist
                if min_gain > 0 and np.sqrt(a0 * a0 + a1 * a1 + a2 * a2) < min_gain:
                    a0 = a1 = a2 = 0.0
                    bound = free
                A[e, row, 0], A[e, row, 1], A[e, row, 2] = a0, a1, a2
                b[e, row] = bound
    return A, b


@numba.njit(cache=True)
def violated(A, b, d):  # pragma: no cover - compiled
    """(B,) bool: rows e where some barrier ``A[e] d[e] >= b[e]`` is broken (A (B, C, 3), b (B, C), d (B, 3))."""
    B, C = b.shape
    out = np.zeros(B, dtype=np.bool_)
    for e in range(B):
        for i in range(C):
            if A[e, i, 0] * d[e, 0] + A[e, i, 1] * d[e, 1] + A[e, i, 2] * d[e, 2] < b[e, i]:
                out[e] = True
                break
    return out


@numba.njit(cache=True)
def point_gains(offsets, cdof, chain, pinv3):  # pragma: no cover - compiled
    """Arm-point gains ``G_k = J_k P`` (K, 3, 3) from MuJoCo's motion dofs, without forming J_k in NumPy.

    Args (float64): offsets (K, 3) each point minus the ``subtree_com`` of its body's root (m); cdof (n, 6) the arm
    dofs' ``data.cdof`` rows (angular, then linear); chain (K, n) 1 where dof i moves point k, else 0; pinv3
    (n, 3) the first three columns of the end-effector Jacobian's damped pseudo-inverse.

    The point Jacobian is MuJoCo's ``mj_jac`` term by term: column i is ``chain_ki (lin_i + ang_i x offset_k)``.
    """
    K, n = offsets.shape[0], cdof.shape[0]
    G = np.zeros((K, 3, 3))
    for k in range(K):
        ox, oy, oz = offsets[k, 0], offsets[k, 1], offsets[k, 2]
        for i in range(n):
            if chain[k, i] == 0.0:
                continue
            wx, wy, wz = cdof[i, 0], cdof[i, 1], cdof[i, 2]
            jx = wy * oz - wz * oy + cdof[i, 3]
            jy = wz * ox - wx * oz + cdof[i, 4]
            jz = wx * oy - wy * ox + cdof[i, 5]
            for c in range(3):
                G[k, 0, c] += jx * pinv3[i, c]
                G[k, 1, c] += jy * pinv3[i, c]
                G[k, 2, c] += jz * pinv3[i, c]
    return G


_warm = False


def warm_up() -> None:
    """Load (or compile) every kernel now, on tiny inputs of the types a tick uses, so that no control tick pays the
    first call's load (milliseconds from the disk cache, about a second per kernel without it). Idempotent."""
    global _warm
    if _warm:
        return
    z3, z4 = np.zeros((1, 1, 3)), np.zeros((1, 1, 3, 3))
    A, b = barrier_rows(z3, z4, np.ones((1, 1)), z3 + 1.0, z3, np.ones((1, 1)), 0.01, 0.0, 0.5, 0.0, -1e9)
    violated(A, b, np.zeros((1, 3)))
    point_gains(np.zeros((1, 3)), np.zeros((1, 6)), np.ones((1, 1)), np.zeros((1, 3)))
    _warm = True
