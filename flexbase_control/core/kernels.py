# SPDX-License-Identifier: BSD-3-Clause
"""The per-cycle mathematics compiled with numba: the transformation T(q), its inverse, Gamma,
Lambda_r and the null-space terms, the task error, the four laws' torques and the torque guard.

The numpy code in :mod:`flexbase_control.core.coordinates`, :mod:`flexbase_control.core.laws` and
:mod:`flexbase_control.core.safety` is the readable reference; these kernels compute the same
quantities in the same order of operations and the test suite holds the two together
(test/test_kernels.py). The control loops run these kernels; pinocchio stays the source of
every rigid-body term (M, C, the centroidal map and its rate, the CoM Jacobian, the frames),
which the callers pass in as pinocchio's own arrays.

A numpy call on a 10 x 10 matrix costs about a microsecond of call overhead, whatever it
computes, and a PA cycle makes about fifty of them; one compiled call makes them all. Each
call's cost is its argument count (about 0.1 us per array to type-check), so the results
are gathered in a few stacked arrays (:class:`Workspace`) and the constants of a law in one
flat vector whose slots are named below, rather than passed one by one.

Compilation: the kernels are compiled with numba's on-disk cache (``cache=True``) when a law is
built (``Law.warm_up``, called by ControllerCore before its first cycle), never inside a loop. numba writes its cache
beside this file, or, where the install location is read-only, under the user's cache
directory (chosen in ``flexbase_control/__init__.py``; ``NUMBA_CACHE_DIR`` overrides both).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

# ---------------------------------------------------------------------------------------------- layout
#: slots of Workspace.mats, each (nv, nv): the transformation, its rate, its inverse, Gamma, J_x (7 x n used)
T_SLOT, DT_SLOT, TINV_SLOT, GAMMA_SLOT, JX_SLOT = 0, 1, 2, 3, 4
#: slots of Workspace.nulls, each (k, n): the carried null-space basis Z and its rate
Z_SLOT, DZ_SLOT = 0, 1
#: slots of Workspace.vecs, each (nv,): xi, r (nb used), g, the task error e (7 used), tau (n used)
XI_SLOT, R_SLOT, G_SLOT, E_SLOT, TAU_SLOT, LAMBDA_R_SLOT = 0, 1, 2, 3, 4, 5
N_VECS = 6

#: the constants vector: scalars first, then fixed-size blocks (padded to 3 base axes, so that the offsets
#: do not depend on the base)
C_M, C_INV_M, C_M_R, C_INV_M_R, C_COM_RATIO, C_DRIFT, C_ELBOW_D, C_SPRING_CUBIC = range(8)
C_MINUS_WEIGHT = 8        # -m g (3)
C_S = 11                  # base axes S (3 x 3, nb columns used), row-major
C_R_OFFSET = 20           # (m_b/m_r) S^T (base CoM offset) (3, nb used)
C_WEIGHT_ON_BASE = 23     # S^T m g (3, nb used)
C_POS_D = 26              # task position x_d relative to the base, base frame (3)
C_R_D = 29                # task rotation R_d (3 x 3), row-major
C_R_B = 38                # base frame rotation R_b (3 x 3), row-major
C_R_DESIRED = 47          # r_c, the arm CoM at the task (3, nb used)
C_SPRING_K = 50           # spring K (3 x 3, nb x nb used), row-major
C_SPRING_C = 59           # cubic hardening c (3, nb used)
C_K_X = 62                # K_x diagonal (7)
C_D_X = 69                # D_x diagonal (7), CI and IVD
C_GAIN_1, C_GAIN_2, C_GAIN_3, C_GAIN_4 = 76, 77, 78, 79  # the law's own gains (see each law)
C_REST = 80               # the rest point b_d (3, nb used), for LVD's base feedback
N_CONSTANTS = 83

#: status codes of the kernels: done; the carried null-space basis must be seeded anew (transform); the
#: transformation is singular; the torque is not finite (the laws)
OK, NEEDS_SEED, SINGULAR, NON_FINITE = 0, 1, 2, 3


class Workspace:
    """The compiled kernels' stacked result arrays for one robot, with named views of each block."""

    def __init__(self, nb: int, n: int):
        nv, k = nb + n, n - nb
        self.nb, self.n, self.nv, self.k = nb, n, nv, k
        self.mats = np.zeros((5, nv, nv))
        self.nulls = np.zeros((2, max(k, 0), n))
        self.vecs = np.zeros((N_VECS, nv))
        self.T, self.dT, self.T_inv, self.Gamma = (self.mats[i] for i in (T_SLOT, DT_SLOT, TINV_SLOT, GAMMA_SLOT))
        self.J_x = self.mats[JX_SLOT][:7, :n]
        self.Z, self.dZ = self.nulls[Z_SLOT], self.nulls[DZ_SLOT]
        self.xi, self.g = self.vecs[XI_SLOT], self.vecs[G_SLOT]
        self.r = self.vecs[R_SLOT][:nb]
        self.e = self.vecs[E_SLOT][:7]
        self.tau = self.vecs[TAU_SLOT][:n]
        self.Lambda_r_flat = self.vecs[LAMBDA_R_SLOT]  # nb x nb row-major in the first nb^2 entries

    @property
    def Lambda_r(self) -> np.ndarray:
        """The CoM block of the transformed inertia (nb, nb), as the last transform computed it."""
        nb = self.nb
        return self.Lambda_r_flat[:nb * nb].reshape(nb, nb)


# ---------------------------------------------------------------------------------------------- helpers
@njit(**_JIT)
def matmul(A, B):
    """A @ B for any memory layout (numba's @ wants contiguous operands); A.T @ B and A.T @ x below pass
    transposed views, which sum in the same order."""
    out = np.empty((A.shape[0], B.shape[1]))
    matmul_into(A, B, out)
    return out


@njit(**_JIT)
def matmul_bt(A, B):
    """A @ B.T, as row-by-row dot products (both operands read along their rows: the null-space algebra's most
    frequent product runs about a tenth faster so than through a transposed view)."""
    out = np.empty((A.shape[0], B.shape[0]))
    matmul_bt_into(A, B, out)
    return out


@njit(**_JIT)
def matmul_at(A, B):
    """A.T @ B."""
    return matmul(A.T, B)


@njit(**_JIT)
def matmul_into(A, B, out):
    """A @ B into ``out`` (neither A nor B), for any memory layout."""
    p, q = A.shape
    r = B.shape[1]
    for i in range(p):
        for j in range(r):
            out[i, j] = 0.0
        for h in range(q):
            a = A[i, h]
            for j in range(r):
                out[i, j] += a * B[h, j]


@njit(**_JIT)
def matmul_bt_into(A, B, out):
    """A @ B.T into ``out`` (neither A nor B)."""
    p, q = A.shape
    r = B.shape[0]
    for i in range(p):
        for j in range(r):
            s = 0.0
            for h in range(q):
                s += A[i, h] * B[j, h]
            out[i, j] = s


@njit(**_JIT)
def matvec(A, x):
    """A @ x for any memory layout."""
    out = np.empty(A.shape[0])
    matvec_into(A, x, out)
    return out


@njit(**_JIT)
def matvec_at(A, x):
    """A.T @ x."""
    return matvec(A.T, x)


@njit(**_JIT)
def _solve(A, B):
    """A^-1 B by Gaussian elimination with partial pivoting (LAPACK's getrf/getrs algorithm); raises
    LinAlgError when A is singular. For these 6 x 6 to 10 x 10 systems a LAPACK call through numba costs
    more in copies and checks than the elimination itself."""
    x = np.empty((A.shape[0], B.shape[1]))
    _solve_into(A, B, np.empty((A.shape[0], A.shape[0])), x)
    return x


@njit(**_JIT)
def _solve_into(A, B, a, x):
    """:func:`_solve` into ``x`` (n, m), with ``a`` (n, n) as the room for the elimination (neither is A or B)."""
    n = A.shape[0]
    m = B.shape[1]
    for i in range(n):
        for j in range(n):
            a[i, j] = A[i, j]
        for j in range(m):
            x[i, j] = B[i, j]
    for col in range(n):
        pivot = col
        largest = abs(a[col, col])
        for i in range(col + 1, n):
            if abs(a[i, col]) > largest:
                largest = abs(a[i, col])
                pivot = i
        if not largest > 0.0:
            raise np.linalg.LinAlgError("singular matrix")
        if pivot != col:
            for j in range(n):
                a[col, j], a[pivot, j] = a[pivot, j], a[col, j]
            for j in range(m):
                x[col, j], x[pivot, j] = x[pivot, j], x[col, j]
        inv = 1.0 / a[col, col]
        for i in range(col + 1, n):
            factor = a[i, col] * inv
            for j in range(col + 1, n):
                a[i, j] -= factor * a[col, j]
            for j in range(m):
                x[i, j] -= factor * x[col, j]
    for col in range(n - 1, -1, -1):
        inv = 1.0 / a[col, col]
        for j in range(m):
            s = x[col, j]
            for h in range(col + 1, n):
                s -= a[col, h] * x[h, j]
            x[col, j] = s * inv


@njit(**_JIT)
def _lu(A):
    """The LU factors of A with partial pivoting (L unit lower, U upper, in one array) and the row swaps."""
    n = A.shape[0]
    a = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            a[i, j] = A[i, j]
    swaps = np.empty(n, dtype=np.int64)
    for col in range(n):
        pivot = col
        largest = abs(a[col, col])
        for i in range(col + 1, n):
            if abs(a[i, col]) > largest:
                largest = abs(a[i, col])
                pivot = i
        if not largest > 0.0:
            raise np.linalg.LinAlgError("singular matrix")
        swaps[col] = pivot
        if pivot != col:
            for j in range(n):
                a[col, j], a[pivot, j] = a[pivot, j], a[col, j]
        inv = 1.0 / a[col, col]
        for i in range(col + 1, n):
            a[i, col] *= inv
            factor = a[i, col]
            for j in range(col + 1, n):
                a[i, j] -= factor * a[col, j]
    return a, swaps


@njit(**_JIT)
def _lu_solve(lu, swaps, b):
    """x with A x = b, from the factors of :func:`_lu`."""
    x = np.empty(b.shape[0])
    _lu_solve_into(lu, swaps, b, x)
    return x


@njit(**_JIT)
def _lu_solve_transposed(lu, swaps, b):
    """x with A^T x = b, from the factors of :func:`_lu` (U^T, then L^T, then the swaps undone)."""
    x = np.empty(b.shape[0])
    _lu_solve_transposed_into(lu, swaps, b, x)
    return x


@njit(**_JIT)
def _lu_solve_into(lu, swaps, b, x):
    """x with A x = b into ``x`` (not ``b``), from the factors of :func:`_lu`."""
    n = b.shape[0]
    for i in range(n):
        x[i] = b[i]
    for i in range(n):
        p = swaps[i]
        if p != i:
            x[i], x[p] = x[p], x[i]
    for i in range(n):
        s = x[i]
        for j in range(i):
            s -= lu[i, j] * x[j]
        x[i] = s
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            s -= lu[i, j] * x[j]
        x[i] = s / lu[i, i]


@njit(**_JIT)
def _lu_solve_transposed_into(lu, swaps, b, x):
    """x with A^T x = b into ``x`` (not ``b``), from the factors of :func:`_lu` (U^T, then L^T, then the swaps
    undone)."""
    n = b.shape[0]
    for i in range(n):
        x[i] = b[i]
    for i in range(n):
        s = x[i]
        for j in range(i):
            s -= lu[j, i] * x[j]
        x[i] = s / lu[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            s -= lu[j, i] * x[j]
        x[i] = s
    for i in range(n - 1, -1, -1):
        p = swaps[i]
        if p != i:
            x[i], x[p] = x[p], x[i]


@njit(**_JIT)
def matvec_into(A, x, out):
    """A @ x into ``out`` (not x), for any memory layout."""
    p, q = A.shape
    for i in range(p):
        s = 0.0
        for h in range(q):
            s += A[i, h] * x[h]
        out[i] = s


@njit(**_JIT)
def _gamma_times(lu, swaps, M, C, dT, x, out, scratch):
    """Gamma x = T^-T (C - M T^-1 T_dot) T^-1 x (8a) into ``out``, by solves with T's factors instead of forming
    Gamma; rows 0-2 of ``scratch`` (nv wide) hold the intermediate vectors."""
    y, t, y_dot = scratch[0], scratch[1], scratch[2]
    _lu_solve_into(lu, swaps, x, y)
    matvec_into(dT, y, t)
    _lu_solve_into(lu, swaps, t, y_dot)
    p, q = C.shape
    for i in range(p):  # C y - M y_dot, each product summed as matvec sums it
        s = 0.0
        for h in range(q):
            s += C[i, h] * y[h]
        m = 0.0
        for h in range(q):
            m += M[i, h] * y_dot[h]
        t[i] = s - m
    _lu_solve_transposed_into(lu, swaps, t, out)
    return out


@njit(**_JIT)
def _lambda_r(lu, swaps, M, nb):
    """Lambda_r = (T^-1 E_r)^T M (T^-1 E_r), E_r the CoM columns nb..2nb of the identity."""
    nv = M.shape[0]
    cols = np.empty((nv, nb))
    unit = np.zeros(nv)
    for a in range(nb):
        unit[nb + a] = 1.0
        cols[:, a] = _lu_solve(lu, swaps, unit)
        unit[nb + a] = 0.0
    return matmul_at(cols, matmul(M, cols))


@njit(**_JIT)
def _mat3(c, offset):
    """The 3 x 3 row-major block of the constants at ``offset``."""
    return c[offset:offset + 9].reshape(3, 3)


@njit(**_JIT)
def log3(R):
    """The rotation vector of R (its matrix logarithm), as pinocchio's log3 computes it."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr >= 3.0:
        theta = 0.0
    elif tr <= -1.0:
        theta = math.pi
    else:
        theta = math.acos((tr - 1.0) / 2.0)
    out = np.zeros(3)
    if theta >= math.pi - 1e-2:
        # near pi the antisymmetric part vanishes: the axis from the largest diagonal entry (Shepperd)
        i0 = 0
        if R[1, 1] > R[i0, i0]:
            i0 = 1
        if R[2, 2] > R[i0, i0]:
            i0 = 2
        i1, i2 = (i0 + 1) % 3, (i0 + 2) % 3
        val = 1.0 + R[i0, i0] - R[i1, i1] - R[i2, i2]
        s = math.sqrt(val) * (1.0 if R[i2, i1] >= R[i1, i2] else -1.0)
        axis = np.zeros(3)
        axis[i0] = s / 2.0
        axis[i1] = 1.0 / (2.0 * s) * (R[i1, i0] + R[i0, i1])
        axis[i2] = 1.0 / (2.0 * s) * (R[i2, i0] + R[i0, i2])
        w = 1.0 / (2.0 * s) * (R[i2, i1] - R[i1, i2])
        norm = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
        angle = 2.0 * math.atan2(norm, w)
        for i in range(3):
            out[i] = angle * axis[i] / norm
        return out
    t = (theta / math.sin(theta) if theta > 1e-4 else 1.0) / 2.0
    out[0] = t * (R[2, 1] - R[1, 2])
    out[1] = t * (R[0, 2] - R[2, 0])
    out[2] = t * (R[1, 0] - R[0, 1])
    return out


# ---------------------------------------------------------------------------------------------- transform
@njit(**_JIT)
def _transform_core(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, dq, nb, seeded):
    """T, T_dot, xi, r, Z and Z_dot of (7), (27) at this cycle's pinocchio terms (see :func:`transform`).

    ``seeded`` says whether nulls[Z_SLOT] holds last cycle's basis (carried to this cycle by projection
    and one Newton-Schulz step) or a fresh orthonormal one (used as it is). Returns OK, NEEDS_SEED when
    the carried basis drifted too far (the caller seeds a new one and calls again) or SINGULAR.
    """
    nv = M.shape[0]
    n = nv - nb
    k = n - nb
    T, dT = mats[T_SLOT], mats[DT_SLOT]
    S = _mat3(c, C_S)[:, :nb]
    # J_p = m S^T J_c: the linear rows of the centroidal map Ag are m J_c (and of dAg, m J_c_dot)
    for a in range(nb):
        for j in range(nv):
            s = 0.0
            ds = 0.0
            for i in range(3):
                s += S[i, a] * Ag[i, j]
                ds += S[i, a] * dAg[i, j]
            T[a, j] = s
            dT[a, j] = ds
    inv_m_r = c[C_INV_M_R]
    for a in range(nb):
        for j in range(nb, nv):
            T[nb + a, j] = T[a, j] * inv_m_r
            dT[nb + a, j] = dT[a, j] * inv_m_r
    # arm CoM relative to the base origin
    r = vecs[R_SLOT]
    for a in range(nb):
        s = 0.0
        for i in range(3):
            s += S[i, a] * (com[i] - base_t[i])
        r[a] = c[C_COM_RATIO] * s - c[C_R_OFFSET + a]
    J = T[nb:2 * nb, nb:]
    dJ = dT[nb:2 * nb, nb:]
    # room for the intermediates below: a few allocations a cycle instead of one per product and solve
    wide = np.empty((4, k, n))    # Zp (then ZM), dZM, a second product, the second solve's right side
    square = np.empty((4, k, k))  # the Gram matrix (then A), dA, its second product, the solves' elimination
    arm = np.empty((2, n, n))     # the arm blocks of M and M_dot
    ZJ = np.empty((k, nb))
    # minus the transpose of the pseudo-inverse of J
    minus_pinv_T = np.empty((nb, n))
    if nb == 1:
        norm2 = 0.0
        for j in range(n):
            norm2 += J[0, j] * J[0, j]
        for j in range(n):
            minus_pinv_T[0, j] = J[0, j] * (-1.0 / norm2)
    else:
        JJ = np.empty((nb, nb))
        matmul_bt_into(J, J, JJ)
        _solve_into(JJ, J, np.empty((nb, nb)), minus_pinv_T)
        for a in range(nb):
            for j in range(n):
                minus_pinv_T[a, j] = -minus_pinv_T[a, j]
    Z = nulls[Z_SLOT]
    if seeded:
        Zp = wide[0]
        matmul_bt_into(Z, J, ZJ)
        matmul_into(ZJ, minus_pinv_T, Zp)
        for i in range(k):
            for j in range(n):
                Zp[i, j] = Z[i, j] + Zp[i, j]
        W = square[0]  # the Gram matrix, then the Newton-Schulz step's factor in its place
        matmul_bt_into(Zp, Zp, W)
        trace = 0.0
        for i in range(k):
            trace += W[i, i]
        if not abs(trace - k) < c[C_DRIFT]:
            return NEEDS_SEED
        for i in range(k):
            for j in range(k):
                W[i, j] = -0.5 * W[i, j]
        for i in range(k):
            W[i, i] += 1.5
        matmul_into(W, Zp, Z)
    dZ = nulls[DZ_SLOT]
    matmul_bt_into(Z, dJ, ZJ)
    matmul_into(ZJ, minus_pinv_T, dZ)
    # N_r,m = (Z M_m Z^T)^-1 Z M_m (27), with the plain arm block (see coordinates.py); the arm blocks are
    # copied once into contiguous arrays, on which the products below run about a third faster
    M_mm = arm[0]
    Mdot_mm = arm[1]  # passivity: M_dot = C + C^T
    for i in range(n):
        for j in range(n):
            M_mm[i, j] = M[nb + i, nb + j]
            Mdot_mm[i, j] = C[nb + i, nb + j] + C[nb + j, nb + i]
    ZM = wide[0]
    matmul_into(Z, M_mm, ZM)
    A = square[0]
    matmul_bt_into(ZM, Z, A)
    dZM = wide[1]
    product = wide[2]
    matmul_into(dZ, M_mm, dZM)
    matmul_into(Z, Mdot_mm, product)
    for i in range(k):
        for j in range(n):
            dZM[i, j] = dZM[i, j] + product[i, j]
    dA = square[1]
    dA_second = square[2]
    matmul_bt_into(dZM, Z, dA)
    matmul_bt_into(ZM, dZ, dA_second)
    for i in range(k):
        for j in range(k):
            dA[i, j] = dA[i, j] + dA_second[i, j]
    N = T[2 * nb:, nb:]
    dN = dT[2 * nb:, nb:]
    _solve_into(A, ZM, square[3], N)
    rhs = wide[3]
    matmul_into(dA, N, product)
    for i in range(k):
        for j in range(n):
            rhs[i, j] = dZM[i, j] - product[i, j]
    _solve_into(A, rhs, square[3], dN)
    matvec_into(T, dq, vecs[XI_SLOT])
    return OK


@njit(**_JIT)
def transform(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, dq, nb, seeded):
    """T, T_dot, T^-1, Gamma, Lambda_r, xi, r, Z and Z_dot of (7), (8a), (27) at this cycle's pinocchio terms.

    ``seeded`` says whether nulls[Z_SLOT] holds last cycle's basis (carried to this cycle by projection
    and one Newton-Schulz step) or a fresh orthonormal one (used as it is). Returns OK, NEEDS_SEED when
    the carried basis drifted too far (the caller seeds a new one and calls again) or SINGULAR.
    The laws' cycles need only Gamma times two vectors and Lambda_r: they call :func:`_transform_core`
    and :func:`_gamma_times` instead of forming T^-1 and Gamma.
    """
    status = _transform_core(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, dq, nb, seeded)
    if status != OK:
        return status
    nv = M.shape[0]
    T, dT = mats[T_SLOT], mats[DT_SLOT]
    T_inv = mats[TINV_SLOT]
    T_inv[:, :] = _solve(T, np.eye(nv))
    M_full = np.empty((nv, nv))
    C_full = np.empty((nv, nv))
    for i in range(nv):
        for j in range(nv):
            M_full[i, j] = M[i, j]
            C_full[i, j] = C[i, j]
    inner = C_full - matmul(M_full, matmul(T_inv, dT))
    mats[GAMMA_SLOT][:, :] = matmul(matmul_at(T_inv, inner), T_inv)
    cols = np.ascontiguousarray(T_inv[:, nb:2 * nb])
    lam = matmul_at(cols, matmul(M_full, cols))
    flat = vecs[LAMBDA_R_SLOT]
    for a in range(nb):
        for b in range(nb):
            flat[a * nb + b] = lam[a, b]
    return OK


# ---------------------------------------------------------------------------------------------- the laws
@njit(**_JIT)
def _gravity(vecs, c, rows, scale):
    """g(q) = -(m J_c)^T g_vec into vecs[G_SLOT], from ``rows`` = J_c (scale 1) or from the centroidal map Ag,
    whose linear rows are m J_c (scale 1/m: the transformation's cycles, for which pinocchio computes Ag)."""
    g = vecs[G_SLOT]
    nv = rows.shape[1]
    for j in range(nv):
        s = 0.0
        for i in range(3):
            s += c[C_MINUS_WEIGHT + i] * rows[i, j]
        g[j] = s * scale
    return g


@njit(**_JIT)
def _task(mats, vecs, c, base_t, ee_t, ee_R, J_local, q_m, elbow, nb):
    """The task error e and its Jacobian J_x (see laws.base.Task) into the workspace."""
    n = q_m.shape[0]
    R_b = _mat3(c, C_R_B)
    R_d = _mat3(c, C_R_D)
    e = vecs[E_SLOT]
    J = mats[JX_SLOT]
    d = np.empty(3)
    for i in range(3):
        d[i] = ee_t[i] - base_t[i]
    rel = matvec_at(R_b, d)
    for i in range(3):
        e[i] = rel[i] - c[C_POS_D + i]
    R_rel = matmul_at(R_b, ee_R)
    rot = log3(matmul_at(R_d, R_rel))
    for i in range(3):
        e[3 + i] = rot[i]
    e[6] = q_m[elbow] - c[C_ELBOW_D]
    for i in range(3):
        for j in range(n):
            s = 0.0
            for h in range(3):
                s += R_rel[i, h] * J_local[h, nb + j]
            J[i, j] = s
            J[3 + i, j] = J_local[3 + i, nb + j]
    for j in range(n):
        J[6, j] = 1.0 if j == elbow else 0.0
    return e, J[:7, :n]


@njit(**_JIT)
def _impedance(mats, vecs, c, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb):
    """tau_imp of (23): g_m - J_x^T (K_x e + D_x J_x q_dot_m)."""
    q_m, dq_m = q[nb:], dq[nb:]
    g = _gravity(vecs, c, Jc, 1.0)
    e, J = _task(mats, vecs, c, base_t, ee_t, ee_R, J_local, q_m, elbow, nb)
    v = matvec(J, dq_m)
    wrench = np.empty(7)
    for i in range(7):
        wrench[i] = c[C_K_X + i] * e[i] + c[C_D_X + i] * v[i]
    return g[nb:] - matvec_at(J, wrench)


@njit(**_JIT)
def ci_torque(mats, vecs, c, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb):
    """Cartesian impedance (23) into vecs[TAU_SLOT]."""
    tau = _impedance(mats, vecs, c, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb)
    vecs[TAU_SLOT][:tau.shape[0]] = tau


@njit(**_JIT)
def ivd_torque(mats, vecs, c, M, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb):
    """Inertial vibration damping (24): tau_imp + M_1 M_2^+ D_b b_dot (C_GAIN_1 = D_b)."""
    tau = _impedance(mats, vecs, c, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb)
    M1 = M[nb:, nb:]
    M2 = M[:nb, nb:]
    M2_pinv = matmul_at(M2, _solve(matmul_bt(M2, M2), np.eye(nb)))
    damping = np.empty(nb)
    for a in range(nb):
        damping[a] = c[C_GAIN_1] * dq[a]
    tau = tau + matvec(M1, matvec(M2_pinv, damping))
    vecs[TAU_SLOT][:tau.shape[0]] = tau


@njit(**_JIT)
def _force(c, b, nb):
    """F(b) = S^T m g - grad psi(b) (8c), for the linear or the cubic spring."""
    F = np.empty(nb)
    if c[C_SPRING_CUBIC] != 0.0:
        for a in range(nb):
            F[a] = c[C_WEIGHT_ON_BASE + a] - c[C_SPRING_K + 4 * a] * (b[a] + c[C_SPRING_C + a] * b[a] ** 3)
    else:
        for a in range(nb):
            s = 0.0
            for j in range(nb):
                s += c[C_SPRING_K + 3 * a + j] * b[j]
            F[a] = c[C_WEIGHT_ON_BASE + a] - s
    return F


@njit(**_JIT)
def _torque_map(mats, vecs, c, F, f, u, nb):
    """tau = T^T col(F/m, f, u) + g over the arm rows, (17)/(29) with B_m = I, into vecs[TAU_SLOT]."""
    T = mats[T_SLOT]
    nv = T.shape[0]
    n = nv - nb
    inputs = np.empty(nv)
    for a in range(nb):
        inputs[a] = F[a] * c[C_INV_M]
        inputs[nb + a] = f[a]
    inputs[2 * nb:] = u
    tau = vecs[TAU_SLOT]
    g = vecs[G_SLOT]
    for j in range(n):
        s = 0.0
        for i in range(nv):
            s += inputs[i] * T[i, nb + j]
        tau[j] = s + g[nb + j]


@njit(**_JIT)
def _null_space_input(nulls, c, xi, gamma_xi_u, e, J, d_v, nb):
    """u of (16)/(25c): Gamma_v col(p, r_dot, 0) - Z grad U - D_v v, given Gamma col(p, r_dot, 0)."""
    grad = np.empty(7)
    for i in range(7):
        grad[i] = c[C_K_X + i] * e[i]
    return gamma_xi_u[2 * nb:] - matvec(nulls[Z_SLOT], matvec_at(J, grad)) - d_v * xi[2 * nb:]


@njit(**_JIT)
def _factor_transform(mats, vecs, M, nb):
    """T's LU factors, and Lambda_r from them into vecs[LAMBDA_R_SLOT]."""
    lu, swaps = _lu(mats[T_SLOT])
    lam = _lambda_r(lu, swaps, M, nb)
    flat = vecs[LAMBDA_R_SLOT]
    for a in range(nb):
        for b in range(nb):
            flat[a * nb + b] = lam[a, b]
    return lu, swaps, lam


@njit(**_JIT)
def lvd_torque(mats, nulls, vecs, c, M, C, Ag, base_t, ee_t, ee_R, J_local, q, elbow, nb):
    """The linear vibration damper (25a-c) via (17) into vecs[TAU_SLOT], after :func:`_transform_core`.

    Gains: C_GAIN_1..4 = K_r, D_r, K_b, D_v; the rest point b_d at C_REST.
    """
    xi = vecs[XI_SLOT]
    r = vecs[R_SLOT]
    b = q[:nb]
    _gravity(vecs, c, Ag, c[C_INV_M])
    lu, swaps, lam = _factor_transform(mats, vecs, M, nb)
    dT = mats[DT_SLOT]
    k_r, d_r, k_b, d_v = c[C_GAIN_1], c[C_GAIN_2], c[C_GAIN_3], c[C_GAIN_4]
    f_r = np.empty(nb)
    for a in range(nb):
        f_r[a] = (-k_r * (r[a] - c[C_R_DESIRED + a]) - d_r * xi[nb + a]
                  + k_b * (b[a] - c[C_REST + a])) / c[C_M_R]
    scratch = np.empty((6, xi.shape[0]))  # the vectors of the two Gamma products below
    f = _gamma_times(lu, swaps, M, C, dT, xi, scratch[4], scratch)[nb:2 * nb] + matvec(lam, f_r)
    e, J = _task(mats, vecs, c, base_t, ee_t, ee_R, J_local, q[nb:], elbow, nb)
    xi_u = scratch[3]
    xi_u[:] = 0.0
    xi_u[:2 * nb] = xi[:2 * nb]
    gamma_xi_u = _gamma_times(lu, swaps, M, C, dT, xi_u, scratch[5], scratch)
    u = _null_space_input(nulls, c, xi, gamma_xi_u, e, J, d_v, nb)
    _torque_map(mats, vecs, c, _force(c, b, nb), f, u, nb)


@njit(**_JIT)
def pa_torque(mats, nulls, vecs, c, M, C, Ag, base_t, ee_t, ee_R, J_local, q, momentum, elbow, nb):
    """The momentum-based approach (13), (14), (16) via (17) into vecs[TAU_SLOT], after :func:`_transform_core`.

    ``momentum`` (3, nb) holds the estimate's rows p, p_dot, p_ddot. Gains: C_GAIN_1..4 = K_r, D_r, D_v, K_p.
    """
    p, dp, ddp = momentum[0], momentum[1], momentum[2]
    xi = vecs[XI_SLOT]
    r = vecs[R_SLOT]
    _gravity(vecs, c, Ag, c[C_INV_M])
    lu, swaps, lam = _factor_transform(mats, vecs, M, nb)
    dT = mats[DT_SLOT]
    k_r, d_r, d_v, k_p = c[C_GAIN_1], c[C_GAIN_2], c[C_GAIN_3], c[C_GAIN_4]
    r_d = np.empty(nb)
    r_dot_d = np.empty(nb)
    r_ddot_d = np.empty(nb)
    for a in range(nb):
        r_d[a] = c[C_R_DESIRED + a] - k_p * p[a]
        r_dot_d[a] = -k_p * dp[a]
        r_ddot_d[a] = -k_p * ddp[a]
    scratch = np.empty((6, xi.shape[0]))  # the vectors of the two Gamma products below
    xi_f = scratch[3]
    xi_f[:] = xi
    xi_f[nb:2 * nb] = r_dot_d
    f = _gamma_times(lu, swaps, M, C, dT, xi_f, scratch[4], scratch)[nb:2 * nb] + matvec(lam, r_ddot_d)
    for a in range(nb):
        f[a] = f[a] - k_r * (r[a] - r_d[a]) - d_r * (xi[nb + a] - r_dot_d[a])
    e, J = _task(mats, vecs, c, base_t, ee_t, ee_R, J_local, q[nb:], elbow, nb)
    xi_u = scratch[3]
    xi_u[:] = 0.0
    xi_u[:2 * nb] = xi[:2 * nb]
    gamma_xi_u = _gamma_times(lu, swaps, M, C, dT, xi_u, scratch[5], scratch)
    u = _null_space_input(nulls, c, xi, gamma_xi_u, e, J, d_v, nb)
    _torque_map(mats, vecs, c, _force(c, q[:nb], nb), f, u, nb)


@njit(**_JIT)
def _finite_status(vecs, n):
    """OK when the torque in vecs[TAU_SLOT] is finite, else NON_FINITE."""
    tau = vecs[TAU_SLOT]
    for i in range(n):
        if not math.isfinite(tau[i]):
            return NON_FINITE
    return OK


# The cycle kernels take the arrays that stay the same from cycle to cycle first (the caller binds them once)
# and the two that change last: pinocchio's new end-effector Jacobian and whether the basis is carried.
@njit(**_JIT)
def ci_cycle(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, Jc, ee_t, ee_R, q, dq, momentum, elbow, nb, J_local,
             seeded):
    """Cartesian impedance (23) into vecs[TAU_SLOT]; OK or NON_FINITE."""
    ci_torque(mats, vecs, c, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb)
    return _finite_status(vecs, q.shape[0] - nb)


@njit(**_JIT)
def ivd_cycle(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, Jc, ee_t, ee_R, q, dq, momentum, elbow, nb, J_local,
              seeded):
    """Inertial vibration damping (24) into vecs[TAU_SLOT]; OK or NON_FINITE."""
    ivd_torque(mats, vecs, c, M, Jc, base_t, ee_t, ee_R, J_local, q, dq, elbow, nb)
    return _finite_status(vecs, q.shape[0] - nb)


@njit(**_JIT)
def lvd_cycle(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, Jc, ee_t, ee_R, q, dq, momentum, elbow, nb, J_local,
              seeded):
    """:func:`_transform_core` then :func:`lvd_torque` in one call (one argument check instead of two); the status."""
    status = _transform_core(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, dq, nb, seeded)
    if status != OK:
        return status
    lvd_torque(mats, nulls, vecs, c, M, C, Ag, base_t, ee_t, ee_R, J_local, q, elbow, nb)
    return _finite_status(vecs, q.shape[0] - nb)


@njit(**_JIT)
def pa_cycle(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, Jc, ee_t, ee_R, q, dq, momentum, elbow, nb, J_local,
             seeded):
    """:func:`_transform_core` then :func:`pa_torque` in one call (one argument check instead of two); the status."""
    status = _transform_core(mats, nulls, vecs, c, M, C, Ag, dAg, com, base_t, dq, nb, seeded)
    if status != OK:
        return status
    pa_torque(mats, nulls, vecs, c, M, C, Ag, base_t, ee_t, ee_R, J_local, q, momentum, elbow, nb)
    return _finite_status(vecs, q.shape[0] - nb)


# ---------------------------------------------------------------------------------------------- the guard
#: flags returned by :func:`guard`
REJECTED, CLAMPED, RATE_LIMITED = 1, 2, 4


@njit(**_JIT)
def guard(tau, previous, limits, max_step, out):
    """The safety layer's torque (see safety.TorqueGuard.apply) into ``out`` and ``previous``; returns flags."""
    n = previous.shape[0]
    flags = 0
    finite = True
    for i in range(n):
        if not math.isfinite(tau[i]):
            finite = False
    if not finite:
        flags |= REJECTED
        for i in range(n):
            out[i] = previous[i]
    else:
        for i in range(n):
            v = min(max(tau[i], -limits[i]), limits[i])
            if v != tau[i]:
                flags |= CLAMPED
            out[i] = v
    largest = 0.0
    for i in range(n):
        largest = max(largest, abs(out[i] - previous[i]))
    if largest > max_step:
        flags |= RATE_LIMITED
        for i in range(n):
            out[i] = previous[i] + min(max(out[i] - previous[i], -max_step), max_step)
    for i in range(n):
        previous[i] = out[i]
    return flags
