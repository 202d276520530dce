"""Compiled kernels of the integrators (numba): the explicit chain integration, the exact checks.

:class:`~dispatch.integrate.explicit.ChainSystem` states its right-hand side
in numpy; for large systems that costs some thirty passes over the state and
three sparse products per evaluation. :func:`chain_rhs` evaluates the same
equations in one pass over the units (the Laplacian rows read in place), and
the ``bs3_*`` kernels fuse the vector arithmetic of a Bogacki–Shampine step
into three passes. They change how the equations are evaluated, not what they
are: ``tests/test_performance_accuracy.py`` checks :func:`chain_rhs` against
``ChainSystem.rhs`` to rounding, and the benchmark (case ``compiled``) shows
what each kernel buys.

For the exact stepper, :func:`exact_block` takes the steps of one active set
and checks their nodes for a switch in one pass, stopping at the first
flagged step, and :func:`interval_flags` is the per-interval test of a
careful step; both evaluate the bounds of
``PiecewiseAffineStepper._flags`` term for term (``tests/test_simulate.py``
compares the runs with and without them).

Compiled on first use and cached on disk (``cache=True``); single-threaded
(``nogil``, so that runs in threads do not serialize).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.sparse as sp

_JIT = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}


@numba.njit(**_JIT)
def chain_rhs(
    X, out, lo, hi, K, gy1, g0, ge, row_nu, row, row_d, phi, phi0, alpha, inv_eps, hz, cz, Fz,
    fz_mask, L_ptr, L_idx, L_val, Lc_ptr, Lc_idx, Lc_val, r, nx, nz, N, inbox,
):  # fmt: skip
    """``dX/dt`` of the chain system, ``X`` and ``out`` of shape (nx + 4, B·N).

    Per-unit arrays are flat over the B·N units of the batch: ``lo``, ``hi``
    and the coefficients (B·N,), ``hz`` and ``cz`` (nz, B·N), ``Fz``
    (nz, nx, B·N) with ``fz_mask`` (nz, nx) marking the non-vanishing terms;
    the Laplacian ``L`` and the estimator's coupling ``Lc`` (N × N) as CSR
    arrays, applied to each variant's block of N units. ``inbox``: the in-box
    output form (the projection acts on ``gy1·ξ_1 − …`` and ``ξ_1`` drives the
    multipliers and the estimator), else the printed one.
    """
    M = X.shape[1]
    imu = nx
    iz = nx + 1
    ieta = nx + 2
    iw = nx + 3
    lmu = np.empty(M)
    lew = np.empty(M)
    lc = np.empty(M)
    # the Laplacian rows, read in place (a gather each)
    for base in range(0, M, N):
        for i in range(N):
            s_mu = 0.0
            s_ew = 0.0
            for p in range(L_ptr[i], L_ptr[i + 1]):
                j = base + L_idx[p]
                s_mu += L_val[p] * X[imu, j]
                s_ew += L_val[p] * (X[ieta, j] + X[iw, j])
            lmu[base + i] = s_mu
            lew[base + i] = s_ew
            s_c = 0.0
            for p in range(Lc_ptr[i], Lc_ptr[i + 1]):
                s_c += Lc_val[p] * X[ieta, base + Lc_idx[p]]
            lc[base + i] = s_c
    # the rest, unit by unit without branches (vectorisable)
    for i in range(M):
        eta = X[ieta, i]
        if inbox:
            y = X[0, i]
            nu = gy1[i] * y - g0[i] - ge[i] * eta - row_nu[i] * X[imu, i]
            nu = min(max(nu, lo[i]), hi[i])
        else:
            y = min(max(X[0, i], lo[i]), hi[i])
            nu = gy1[i] * y - g0[i] - ge[i] * eta - row_nu[i] * X[imu, i]
        for k in range(r):
            nu -= X[k, i] * K[k]
        out[r - 1, i] = nu
        out[imu, i] = row[i] * y - row_d[i] - X[iz, i] - lmu[i] * alpha
        out[iz, i] = lmu[i] * alpha
        out[ieta, i] = (phi[i] * y + phi0[i] - eta - lew[i]) * inv_eps
        out[iw, i] = lc[i] * inv_eps
    for k in range(r - 1):
        for i in range(M):
            out[k, i] = X[k + 1, i]
    for j in range(nz):
        for i in range(M):
            out[r + j, i] = hz[j, i] * out[r - 1, i] + cz[j, i]
        for k in range(nx):
            if fz_mask[j, k]:
                for i in range(M):
                    out[r + j, i] += Fz[j, k, i] * X[k, i]
    return out


@numba.njit(**_JIT)
def bs3_stage(x, k, c, out):
    """``out = x + c·k``."""
    for i in range(x.size):
        out[i] = x[i] + c * k[i]


@numba.njit(**_JIT)
def bs3_solution(x, k1, k2, k3, h, dx, x_new):
    """``dx = h(2/9 k1 + 1/3 k2 + 4/9 k3)``, ``x_new = x + dx``."""
    a1 = 2.0 / 9.0 * h
    a2 = h / 3.0
    a3 = 4.0 / 9.0 * h
    for i in range(x.size):
        d = a1 * k1[i] + a2 * k2[i] + a3 * k3[i]
        dx[i] = d
        x_new[i] = x[i] + d


@numba.njit(**_JIT)
def bs3_error(k1, k4, dx, h, inv_scale, groups, width):
    """Largest RMS over ``groups`` systems of ``(h/2 (k1 + k4) − dx)·inv_scale / 4``.

    The state is (blocks, groups, width); ``groups = 1``: the RMS of the whole state.
    """
    n = k1.size
    blocks = n // (groups * width)
    per = np.zeros(groups)
    for blk in range(blocks):
        for g in range(groups):
            base = (blk * groups + g) * width
            acc = 0.0
            for i in range(base, base + width):
                e = (0.5 * h * (k1[i] + k4[i]) - dx[i]) * inv_scale[i]
                acc += e * e
            per[g] += acc
    worst = 0.0
    for g in range(groups):
        if per[g] > worst:
            worst = per[g]
    return 0.25 * math.sqrt(worst * groups / n)


def chain_evaluator(chain: object) -> object | None:
    """``fun(X, out)`` evaluating ``chain.rhs`` by :func:`chain_rhs`, or None.

    The compiled kernel is used only if it reproduces ``chain.rhs`` on a probe
    state to rounding (``rtol`` 1e-12): a chain system whose equations the
    kernel does not know (or whose attributes it cannot read) keeps its numpy
    evaluation.
    """
    try:
        B, N, nb = chain.B, chain.N, chain.nb  # type: ignore[attr-defined]

        def wide(a: object, lead: int = 0) -> np.ndarray:
            """Per-unit values (…, N) or (…, B, N) over the flat B·N units of the batch."""
            a = np.asarray(a, dtype=float)
            head, tail = a.shape[:lead], a.shape[lead:]
            if tail not in ((N,), (B, N)):
                raise ValueError(f"unexpected shape {a.shape}")
            return np.ascontiguousarray(np.broadcast_to(a.reshape(*head, -1, N), (*head, B, N))).reshape(*head, B * N)

        def csr(M: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            A = sp.csr_array(np.asarray(M).T if isinstance(M, np.ndarray) else M)
            return A.indptr.astype(np.int64), A.indices.astype(np.int64), A.data.astype(float)

        nz, nx = chain.nz, chain.nx  # type: ignore[attr-defined]
        mask = np.zeros((nz, nx), dtype=np.bool_)
        for j, terms in enumerate(chain._fz_terms):  # type: ignore[attr-defined]
            mask[j, list(terms)] = True
        # the dense path keeps Lᵀ (it multiplies from the right): transpose back
        L = csr(chain._L)  # type: ignore[attr-defined]
        Lc = csr(chain._Lc)  # type: ignore[attr-defined]
        args = (
            wide(chain.lo), wide(chain.hi), np.asarray(chain.K, dtype=float),  # type: ignore[attr-defined]
            wide(chain.gy1), wide(chain.g0), wide(chain.ge), wide(chain.row_nu),  # type: ignore[attr-defined]
            wide(chain.row), wide(chain.row_d), wide(chain.phi), wide(chain.phi0),  # type: ignore[attr-defined]
            float(chain.consensus_gain), float(chain.inv_eps),  # type: ignore[attr-defined]
            wide(chain.hz_t, 1), wide(chain.cz, 1), wide(chain.Fz_t, 2), mask, *L, *Lc,  # type: ignore[attr-defined]
            int(chain.r), int(nx), int(nz), int(N), bool(chain.inbox),  # type: ignore[attr-defined]
        )  # fmt: skip
    except (AttributeError, TypeError, ValueError):
        return None
    shape = (nb, B * N)

    def fun(X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        flat = np.empty(X.size) if out is None else out
        chain_rhs(X.reshape(shape), flat.reshape(shape), *args)
        return flat

    rng = np.random.default_rng(0)
    probe = rng.standard_normal(nb * B * N) * 10.0
    want = chain.rhs(probe)  # type: ignore[attr-defined]
    got = fun(probe)
    if not np.allclose(got, want, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(want)))):
        return None
    return fun


@numba.njit(**_JIT)
def _interval(sg, bd, tl, xa, da, xb, db, d4, delta, safety):
    """``(crossed, suspect)`` of ``sg·(s − bd)`` between two nodes (see ``_flags``)."""
    fa = sg * (xa - bd)
    fb = sg * (xb - bd)
    ga = sg * da
    gb = sg * db
    if fb < -tl:
        return True, False
    k = safety * d4
    c1 = fa + ga * (0.25 * delta)
    c3 = fb - gb * (0.25 * delta)
    c2 = 0.5 * (fa + fb) + (ga - gb) * (delta / 6.0) - k * (delta**4 / 144.0)
    return False, min(min(c1, c3), c2) < -tl


@numba.njit(**_JIT)
def interval_flags(V, sign, bound, tol, delta, safety, neg, sus):
    """Per interval of the nodes ``V`` (nodes, 3, C): crossed and suspect, into ``neg``, ``sus``.

    ``neg`` and ``sus`` have shape (nodes − 1, 2, C). The watched functions
    are ``sign·(s − bound)`` (2, C); ``V[:, 0]`` holds ``s``, ``V[:, 1]`` its
    derivative and ``V[:, 2]`` its fourth derivative at the nodes, bounded
    between them by ``safety`` times the larger sampled value.
    """
    C = V.shape[2]
    for i in range(V.shape[0] - 1):
        for c in range(C):
            d4 = max(abs(V[i, 2, c]), abs(V[i + 1, 2, c]))
            for f in range(2):
                crossed, suspect = _interval(sign[f, c], bound[f, c], tol[f, c], V[i, 0, c],
                                             V[i, 1, c], V[i + 1, 0, c], V[i + 1, 1, c], d4, delta, safety)  # fmt: skip
                neg[i, f, c] = crossed
                sus[i, f, c] = suspect


@numba.njit(**_JIT)
def exact_block(PT, xa, steps, n, m, first, sign, bound, tol, delta, safety, limit, Z):
    """Steps of one active set until a check node is flagged: ``(clean steps, blown?)``.

    ``PT`` is the transposed stack (n+1, rows): one step maps the augmented
    state ``xa`` to ``Z[j] = PT.T @ xa``, whose first n+1 entries are the state
    after the step and whose others the check rows at its m nodes (3·C each:
    ``s``, ``ds/dt``, ``d⁴s/dt⁴``). ``first``: the check rows at the start (3·C).
    Step j is clean if none of its m intervals is flagged and its state stays
    below ``limit`` in magnitude; the first unclean step ends the block
    (``blown`` says whether by the limit).
    """
    n1 = n + 1
    R = PT.shape[1]
    C = sign.shape[1]
    px = first[:C].copy()
    pd = first[C : 2 * C].copy()
    p4 = np.abs(first[2 * C : 3 * C])
    prev = xa.copy()
    for j in range(steps):
        row = Z[j]
        for r in range(R):
            row[r] = 0.0
        for c in range(n1):  # column by column: contiguous, vectorisable
            x = prev[c]
            for r in range(R):
                row[r] += PT[c, r] * x
        flagged = False
        for node in range(m):
            base = n1 + 3 * C * node
            for c in range(C):
                xb = row[base + c]
                db = row[base + C + c]
                d4b = abs(row[base + 2 * C + c])
                d4 = max(p4[c], d4b)
                for f in range(2):
                    crossed, suspect = _interval(sign[f, c], bound[f, c], tol[f, c], px[c], pd[c],
                                                 xb, db, d4, delta, safety)  # fmt: skip
                    if crossed or suspect:
                        flagged = True
                px[c] = xb
                pd[c] = db
                p4[c] = d4b
        if flagged:
            return j, False
        for i in range(n):
            if not abs(row[i]) < limit:
                return j, True
        for c in range(n1):
            prev[c] = row[c]
    return steps, False
