"""The spectral radius of a linear map known only by its action on vectors.

ARPACK (``which="LM"``, a loose tolerance) locates the outer eigenvalues; a block
Krylov space started from its Ritz vectors and from vectors the caller knows to lie
near the top (the sampled-data certificate's slow modes) resolves them by
Rayleigh–Ritz. A Ritz pair is *resolved* when its residual is below
``_RITZ_RESIDUAL`` of its value, *located* when below ``_RITZ_LOCATED``: an eigenvalue
is near, the space does not yet hold it well. While a located pair lies above every
resolved one, the space grows from the located pairs' residuals (a block Krylov space
of ``_REFINE_STEPS`` steps each time, at most ``_REFINE_ROUNDS`` times) and the pairs
are taken again, so that the answer never falls to a smaller resolved eigenvalue
because the top one passed the residual test only nearly (an ARPACK pair converged to
its tolerance sits just at the bound it would have to pass).

ARPACK's random vectors (drawn when its Krylov space closes and it needs a new start;
in scipy ≥ 1.17 from a generator the caller may seed, from entropy otherwise) come from
a fixed seed, so that one operator gives one answer in every process.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import scipy.linalg
import scipy.sparse.linalg as spla

from dispatch.errors import GainError

__all__ = ["operator_radius"]

# ARPACK: eigenvalues sought, Krylov vectors, restarts, tolerance, the seed of its random
# restarts (passed where scipy lets a caller seed them: ``rng`` since scipy 1.17).
_ARPACK_EIGENVALUES = 4
_ARPACK_VECTORS = 60
_ARPACK_MAXITER = 100
_ARPACK_TOL = 1e-6
_ARPACK_SEED = 0
_SEEDABLE = "rng" in inspect.signature(spla.eigs).parameters
# The steps of each block Krylov space; the times it is grown from the located pairs.
_REFINE_STEPS = 6
_REFINE_ROUNDS = 4
# A Ritz pair is resolved below the first residual (of its value), located below the second.
_RITZ_RESIDUAL = 1e-9
_RITZ_LOCATED = 1e-4


def arpack_seed() -> dict[str, int]:
    """``eigs``'s keyword seeding its random restarts (empty where scipy has none).

    Returns
    -------
    dict

    Examples
    --------
    >>> set(arpack_seed()) <= {"rng"}
    True
    """
    return {"rng": _ARPACK_SEED} if _SEEDABLE else {}


def _grow(
    op: spla.LinearOperator, V: np.ndarray, basis: np.ndarray, images: np.ndarray, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """``basis`` (orthonormal) extended by the block Krylov space of ``steps`` steps from
    ``V``, and ``images`` (the operator applied to ``basis``) with it."""
    for _ in range(steps):
        scale = float(np.max(np.linalg.norm(V, axis=0))) if V.size else 0.0
        V = V - basis @ (basis.T @ V)
        V = V - basis @ (basis.T @ V)  # twice is enough (Kahan)
        Qv, rr, _ = scipy.linalg.qr(V, mode="economic", pivoting=True)
        # what is left of the block against its size before: roundoff is no direction
        V = Qv[:, np.abs(np.diag(rr)) > 1e-8 * scale] if rr.size else Qv
        if not V.shape[1]:
            break
        V = V - basis @ (basis.T @ V)
        FV = np.column_stack([op.matvec(c) for c in V.T])
        basis, images = np.hstack([basis, V]), np.hstack([images, FV])
        V = FV
    return basis, images


def operator_radius(op: spla.LinearOperator, start: np.ndarray | None = None) -> float:
    """The largest modulus among the eigenvalues of ``op``, never formed.

    Parameters
    ----------
    op : scipy.sparse.linalg.LinearOperator
        A real square operator of at least 3 rows.
    start : numpy.ndarray, shape (rows, k), optional
        Vectors near the top of the spectrum, added to ARPACK's in the first space.

    Returns
    -------
    float
        inf when the operator gives a value that is not finite.

    Raises
    ------
    GainError
        When no eigenvalue is resolved or located.

    Examples
    --------
    >>> import numpy as np, scipy.sparse.linalg as spla
    >>> d = np.linspace(0.1, 0.9, 300)
    >>> op = spla.LinearOperator((300, 300), matvec=lambda v: d * v.ravel(), dtype=float)
    >>> round(operator_radius(op), 12)
    0.9
    """
    size = op.shape[0]
    v0 = np.random.default_rng(0).standard_normal(size)
    try:
        vals, vecs = spla.eigs(op, k=min(_ARPACK_EIGENVALUES, size - 2), which="LM", v0=v0,
                               tol=_ARPACK_TOL, ncv=min(size, _ARPACK_VECTORS),
                               maxiter=_ARPACK_MAXITER, **arpack_seed())  # fmt: skip
    except spla.ArpackNoConvergence as exc:  # its converged pairs still start the space
        vals, vecs = exc.eigenvalues, exc.eigenvectors
    if not np.all(np.isfinite(vals)):
        return math.inf
    V = np.hstack([np.real(vecs), np.imag(vecs), *([] if start is None else [start])])
    empty = np.zeros((size, 0))
    basis, images = _grow(op, V, empty, empty, _REFINE_STEPS)
    for round_ in range(_REFINE_ROUNDS + 1):
        if not np.all(np.isfinite(images)):
            return math.inf
        theta, Y = scipy.linalg.eig(basis.T @ images)
        R = images @ Y - (basis @ Y) * theta  # basis orthonormal: |basis Y| = |Y| = 1
        modulus = np.abs(theta)
        residual = np.linalg.norm(R, axis=0) / np.maximum(modulus, 1e-300)
        resolved = residual <= _RITZ_RESIDUAL
        top = float(np.max(modulus[resolved])) if np.any(resolved) else -1.0
        located = (residual <= _RITZ_LOCATED) & ~resolved & (modulus > top)
        if not np.any(located) or round_ == _REFINE_ROUNDS:
            break
        grow = R[:, located] / np.linalg.norm(R[:, located], axis=0)
        basis, images = _grow(op, np.hstack([grow.real, grow.imag]), basis, images,
                              _REFINE_STEPS)  # fmt: skip
    if top < 0.0 and not np.any(located):
        raise GainError("no eigenvalue of the period map could be resolved",
                        field="communication")  # fmt: skip
    # still only located after every round: the larger value (a radius too small is unsafe)
    return max(top, float(np.max(modulus[located], initial=0.0)))
