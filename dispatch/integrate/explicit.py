"""Explicit integration of large affine closed loops in the chain coordinates."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from dispatch.control.loop import NetworkLoop
from dispatch.control.normalize import normalization_gains
from dispatch.control.rule import ClosedLoop
from dispatch.errors import DispatchError
from dispatch.integrate.base import (
    Diverged,
    Integration,
    Progress,
    Stop,
    blas_threads,
    block_magnitudes,
    compiled_kernels,
)
from dispatch.options import get as option


class ChainSystem:
    """The closed loop of a scalar affine game in chain coordinates, for a batch of variants.

    For games with n = l = m = 1 (the dispatch game), each channel's plant state
    is mapped exactly to ``s = (ξ_1 … ξ_r, ζ)``: the chain coordinates
    ``ξ = T x + t_d·d`` of the wrapping and the zero-dynamics coordinates
    ``ζ = Z x`` (Z spans the complement of T's rows). Under the linearizing
    feedback the chain is exact, ``ξ_k' = ξ_(k+1)``, ``ξ_r' = ν``, and
    ``ζ' = F s + h ν + c``. With the Laplacian applied to whole (B, N) blocks the
    right-hand side costs three sparse products and a few vector operations,
    several times less than the assembled sparse system. ``B`` variants that
    share the plants' dynamics, the limits, the graph and the gains (demand and
    cost coefficients may differ) are integrated as one system.

    Both output forms: with ``q`` the output that drives the rule (``ξ_1`` in
    the in-box form, ``y = clip(ξ_1)`` in the printed one) and
    ``h = Γ(g0 + ge·η + row·μ)``,

        ν = −K·ξ + clip(gy1·ξ_1 − h)      (in-box)
        ν = −K·ξ + gy1·y − h              (printed)
        μ' = κ(row·q − row_d) − z − αLμ,   ε η' = phi·q + phi0 − η − L(η + w)

    with ``gy1 = 1 − Γ·gy``; Γ and κ follow each variant's own curvatures
    ``gy`` (:func:`dispatch.control.normalize.normalization_gains`).

    Coefficient arrays have shape (N,) or (B, N); given ones (``g0``, ``gy``,
    ``ge``, ``row``, ``row_d``, ``phi``, ``phi0``) are the game's, before Γ and κ.
    """

    def __init__(
        self, loop: ClosedLoop, demand: np.ndarray | None = None, g0: np.ndarray | None = None,
        gy: np.ndarray | None = None, ge: np.ndarray | None = None, row: np.ndarray | None = None,
        row_d: np.ndarray | None = None, phi: np.ndarray | None = None,
        phi0: np.ndarray | None = None,
    ):  # fmt: skip
        game, ch, gains = loop.game, loop.channels, loop.gains
        N = game.n_players
        y0 = np.zeros((N, 1))
        e0 = np.zeros((N, 1))
        self.N, self.r, self.nx = N, ch.order, ch.n_states
        self.nz = self.nx - self.r
        dist = ch.dist if demand is None else np.asarray(demand, dtype=float)
        self.B = 1 if dist.ndim == 1 else dist.shape[0]
        dist = np.broadcast_to(dist, (self.B, N))

        def coef(value: np.ndarray | None, default: np.ndarray) -> np.ndarray:
            return np.asarray(default if value is None else value, dtype=float)

        curvature = coef(gy, game.grad_y(y0, e0)[:, 0, 0])
        gamma, kappa = normalization_gains(
            curvature, gains.gradient_gain, gains.multiplier_step, gains.normalization
        )
        kappa = np.asarray(kappa)[..., None]
        self.inbox = gains.output == "in-box"
        self.g0 = gamma * coef(g0, game.grad(y0, e0)[:, 0])
        self.gy1 = 1.0 - gamma * curvature
        self.ge = gamma * coef(ge, game.grad_eta(y0, e0)[:, 0, 0])
        row_a = coef(row, game.rows.A[:, 0, 0])
        self.row_nu = gamma * row_a
        self.row = kappa * row_a
        self.row_d = kappa * coef(row_d, game.rows.d[:, 0])
        self.phi = N * coef(phi, game.phi_y(y0)[:, 0, 0])
        self.phi0 = N * coef(phi0, game.phi(y0)[:, 0])
        self.lo, self.hi = loop._lo, loop._hi
        self.K = gains.K
        self.consensus_gain = gains.consensus_gain
        self.integral_rate = gains.consensus_gain * gains.integral_gain  # z' = β_z·α·(Lμ)
        self.inv_eps = 1.0 / gains.epsilon
        # Chain and zero-dynamics coordinates, per channel: ζ are plant states themselves
        # (those a pivoted QR of T leaves out, ω for the turbine-governor family), so
        # that their dynamics stay sparse; an orthogonal complement of T's rows if that
        # basis is ill-conditioned for some unit.
        T = ch.T
        Z = np.zeros((N, self.nz, self.nx))
        if self.nz:
            piv = scipy.linalg.qr(T[0], pivoting=True, mode="r")[1]
            for j, state in enumerate(sorted(piv[self.r :])):
                Z[:, j, state] = 1.0
        S = np.concatenate([T, Z], axis=1)
        if self.nz and not np.all(np.linalg.cond(S) < 1e8):
            Z = np.linalg.svd(T)[2][:, self.r :, :]  # rows orthogonal to T's
            S = np.concatenate([T, Z], axis=1)
        self.S = S
        self.Sinv = np.linalg.inv(S)
        fb = ch.B / ch.g[:, None]  # (N, nx)
        Acl = ch.A - np.einsum("ci,cj->cij", fb, ch.f_x)
        self.Fz = np.einsum("czi,cij,cjk->czk", Z, Acl, self.Sinv)  # (N, nz, nx)
        self.hz = np.einsum("czi,ci->cz", Z, fb)
        ez = np.einsum("czi,ci->cz", Z, ch.E - fb * ch.f_d[:, None])
        # c_z = Z(E − B f_d/g)·d − F_z·s_d with s_d = [t_d·d; 0]
        self.cz_coef = ez - np.einsum("czk,ck->cz", self.Fz[:, :, : self.r], ch.t_d)
        self.t_d = ch.t_d
        self.dist = dist
        self.cz = self.cz_coef[None, :, :] * dist[:, :, None]  # (B, N, nz)
        self.cz = np.ascontiguousarray(np.moveaxis(self.cz, 2, 0))  # (nz, B, N)
        self.hz_t = np.ascontiguousarray(self.hz.T)  # (nz, N)
        self.Fz_t = np.ascontiguousarray(np.moveaxis(self.Fz, 0, 2))  # (nz, nx, N)
        # Terms of the zero dynamics that vanish (up to rounding of the transform).
        big = np.max(np.abs(self.Fz_t), axis=(1, 2), keepdims=True) if self.nz else 0.0
        self._fz_terms = [
            [
                k
                for k in range(self.nx)
                if np.max(np.abs(self.Fz_t[j, k])) > 1e-13 * float(big[j, 0, 0])
            ]
            for j in range(self.nz)
        ]
        for j in range(self.nz):
            for k in range(self.nx):
                if k not in self._fz_terms[j]:
                    self.Fz_t[j, k] = 0.0
        L = loop.L
        coupling = loop.LT if gains.estimator == "transpose" else loop.L
        if N <= 64:
            self._L = L.toarray().T.copy()
            self._Lc = coupling.toarray().T.copy()
            self._dense = True
        else:
            self._L = sp.csr_array(L)
            self._Lc = sp.csr_array(coupling)
            self._dense = False
        self.nb = self.nx + 4
        self.size = self.nb * self.B * N
        self._tmp = np.empty((self.B, N))

    def _lap(self, M: Any, X: np.ndarray) -> np.ndarray:
        if self._dense:
            return X @ M
        if self.B == 1:
            return (M @ X[0])[None, :]
        return (M @ X.T).T

    def from_loop_state(self, x: np.ndarray) -> np.ndarray:
        """Loop-layout states (…, size_loop) of every variant → flat chain state (B·…)."""
        x = np.broadcast_to(x, (self.B, x.shape[-1]))
        N, nx = self.N, self.nx
        plant = x[:, : N * nx].reshape(self.B, N, nx)
        s = np.einsum("cij,bcj->bci", self.S, plant)
        s[:, :, : self.r] += self.t_d[None] * self.dist[:, :, None]
        rest = x[:, N * nx :].reshape(self.B, 4, N)
        out = np.empty((self.nb, self.B, N))
        out[: self.nx] = np.moveaxis(s, 2, 0)
        out[self.nx :] = np.moveaxis(rest, 1, 0)
        return out.ravel()

    def to_loop_state(self, X: np.ndarray) -> np.ndarray:
        """Flat chain state → loop-layout states, shape (B, size_loop)."""
        X = X.reshape(self.nb, self.B, self.N)
        s = np.moveaxis(X[: self.nx], 0, 2).copy()  # (B, N, nx)
        s[:, :, : self.r] -= self.t_d[None] * self.dist[:, :, None]
        plant = np.einsum("cij,bcj->bci", self.Sinv, s)
        rest = np.moveaxis(X[self.nx :], 0, 1)  # (B, 4, N)
        return np.concatenate([plant.reshape(self.B, -1), rest.reshape(self.B, -1)], axis=1)

    def outputs(self, X: np.ndarray) -> np.ndarray:
        """``y = P_Ω(ξ_1)`` of every variant, (B, N)."""
        return np.clip(X.reshape(self.nb, self.B, self.N)[0], self.lo, self.hi)

    def block(self, X: np.ndarray, name: str) -> np.ndarray:
        X = X.reshape(self.nb, self.B, self.N)
        return X[self.nx + ("mu", "z", "eta", "w").index(name)]

    def rhs(self, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``dX/dt`` (flat), written into ``out`` if given (no large allocation per call)."""
        r, nx = self.r, self.nx
        X = X.reshape(self.nb, self.B, self.N)
        flat = np.empty(X.size) if out is None else out
        out = flat.reshape(self.nb, self.B, self.N)
        tmp = self._tmp
        xi1 = X[0]
        mu, z, eta, w = X[nx], X[nx + 1], X[nx + 2], X[nx + 3]
        nu = out[r - 1]
        # In-box: ν = −K·ξ + clip(ξ_1 − Γ(g0 + gy·ξ_1 + ge·η + A_i μ)), ξ_1 drives the
        # rest; printed: ν = −K·ξ + y − Γ(g0 + gy·y + ge·η + A_i μ), y = clip(ξ_1).
        if self.inbox:
            y = xi1
        else:
            y = np.maximum(xi1, self.lo)
            np.minimum(y, self.hi, out=y)
        np.multiply(self.gy1, y, out=nu)
        nu -= self.g0
        np.multiply(self.ge, eta, out=tmp)
        nu -= tmp
        np.multiply(self.row_nu, mu, out=tmp)
        nu -= tmp
        if self.inbox:
            np.maximum(nu, self.lo, out=nu)
            np.minimum(nu, self.hi, out=nu)
        for k in range(r):
            np.multiply(X[k], self.K[k], out=tmp)
            nu -= tmp
        if r > 1:
            out[: r - 1] = X[1:r]
        for j in range(self.nz):
            dz = out[r + j]
            np.multiply(self.hz_t[j], nu, out=dz)
            dz += self.cz[j]
            for k in self._fz_terms[j]:
                np.multiply(self.Fz_t[j, k], X[k], out=tmp)
                dz += tmp
        Lmu = self._lap(self._L, mu)
        np.add(eta, w, out=tmp)
        Lew = self._lap(self._L, tmp)
        dmu = out[nx]
        np.multiply(self.row, y, out=dmu)
        dmu -= self.row_d
        dmu -= z
        np.multiply(Lmu, self.consensus_gain, out=out[nx + 1])
        dmu -= out[nx + 1]
        if self.integral_rate != self.consensus_gain:
            np.multiply(Lmu, self.integral_rate, out=out[nx + 1])
        deta = out[nx + 2]
        np.multiply(self.phi, y, out=deta)
        deta += self.phi0
        deta -= eta
        deta -= Lew
        deta *= self.inv_eps
        np.multiply(self._lap(self._Lc, eta), self.inv_eps, out=out[nx + 3])
        return flat


def chain_function(chain: ChainSystem) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], bool]:
    """``(chain.rhs or its compiled evaluation where that reproduces it, compiled?)``."""
    kernels = compiled_kernels()
    fun = None if kernels is None else kernels.chain_evaluator(chain)
    return (chain.rhs, False) if fun is None else (fun, True)


CHUNK = 16384  # vector operations of a step run chunk by chunk, in cache


def bs3(
    fun: Callable[[np.ndarray, np.ndarray], np.ndarray], x0: np.ndarray, t_eval: np.ndarray,
    rtol: float, atol: np.ndarray, observe: Callable[[int, np.ndarray], bool],
    max_steps: int = 10_000_000, groups: tuple[int, int] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Bogacki–Shampine 3(2) with FSAL, PI step control and cubic Hermite output.

    ``fun(x, out)`` writes ``dx/dt`` into ``out``. A step is accepted when the
    RMS over the components of ``err_i / (atol_i + rtol·|x_i|)`` is at most 1
    (``|x_i|`` refreshed every few steps). ``observe(i, x)`` receives the state
    at ``t_eval[i]`` and returns True to stop. All work arrays are allocated
    once; for large systems the vector arithmetic of a step costs as much as
    the three evaluations of ``fun``, so it is kept to 15 passes over the state
    (in cache-sized chunks). ``groups = (B, m)``: the state is ``(blocks, B, m)``,
    B independent systems, and the error test takes the largest of their RMS
    norms (each system as accurate as on its own).
    """
    n = x0.size
    kernels = compiled_kernels()
    x = np.array(x0, dtype=float)
    x_new, tmp, xs, dx = (np.empty(n) for _ in range(4))
    k1, k2, k3, k4 = (np.empty(n) for _ in range(4))
    chunks = [slice(i, min(i + CHUNK, n)) for i in range(0, n, CHUNK)]
    e_buf = np.empty(min(n, CHUNK))
    e_all = np.empty(n) if groups is not None else None
    inv_scale = np.empty(n)
    t, t_end, T = float(t_eval[0]), float(t_eval[-1]), t_eval.size
    fun(x, k1)
    nfev, steps, rejected = 1, 0, 0
    if observe(0, x):
        return {"nfev": nfev, "steps": steps, "rejected": rejected, "stopped_at": 0}

    def refresh_scale() -> None:
        np.abs(x, out=inv_scale)
        np.multiply(inv_scale, rtol, out=inv_scale)
        np.add(inv_scale, atol, out=inv_scale)
        np.reciprocal(inv_scale, out=inv_scale)

    refresh_scale()
    d0 = float(np.sqrt(np.mean((x * inv_scale) ** 2)))
    d1 = float(np.sqrt(np.mean((k1 * inv_scale) ** 2)))
    h = 0.01 * d0 / d1 if d0 > 1e-5 and d1 > 1e-5 else 1e-6
    h = min(h, t_end - t)
    err_old = 1e-4
    i = 1
    while i < T:
        if steps + rejected >= max_steps:
            raise DispatchError(
                "the explicit integrator exceeded its step budget", field="simulation"
            )
        last = t + h >= t_end - 1e-12 * max(1.0, abs(t_end))
        if last:
            h = t_end - t
        if kernels is not None:  # the same arithmetic, fused into one pass each
            kernels.bs3_stage(x, k1, 0.5 * h, tmp)
            fun(tmp, k2)
            kernels.bs3_stage(x, k2, 0.75 * h, tmp)
            fun(tmp, k3)
            kernels.bs3_solution(x, k1, k2, k3, h, dx, x_new)
            fun(x_new, k4)
            nfev += 3
            g, width = (1, n) if groups is None else groups
            en = kernels.bs3_error(k1, k4, dx, h, inv_scale, g, width)
        else:
            for c in chunks:
                np.multiply(k1[c], 0.5 * h, out=tmp[c])
                tmp[c] += x[c]
            fun(tmp, k2)
            for c in chunks:
                np.multiply(k2[c], 0.75 * h, out=tmp[c])
                tmp[c] += x[c]
            fun(tmp, k3)
            for c in chunks:  # dx = h (2/9 k1 + 1/3 k2 + 4/9 k3), x_new = x + dx
                d, w = dx[c], e_buf[: c.stop - c.start]
                np.multiply(k1[c], 2.0 / 9.0 * h, out=d)
                np.multiply(k2[c], h / 3.0, out=w)
                d += w
                np.multiply(k3[c], 4.0 / 9.0 * h, out=w)
                d += w
                np.add(x[c], d, out=x_new[c])
            fun(x_new, k4)
            nfev += 3
            # err = h(5/72 k1 − 1/12 k2 − 1/9 k3 + 1/8 k4) = [h/2 (k1 + k4) − dx] / 4
            acc = 0.0
            for c in chunks:
                e = e_buf[: c.stop - c.start]
                np.add(k1[c], k4[c], out=e)
                e *= 0.5 * h
                e -= dx[c]
                e *= inv_scale[c]
                if e_all is None:
                    acc += float(np.dot(e, e))
                else:
                    np.multiply(e, e, out=e_all[c])
            if e_all is None or groups is None:
                en = 0.25 * math.sqrt(acc / n)
            else:
                per = e_all.reshape(-1, groups[0], groups[1]).sum(axis=(0, 2))
                en = 0.25 * math.sqrt(float(np.max(per)) * groups[0] / n)
        if not math.isfinite(en):
            en = math.inf
        if en <= 1.0:
            steps += 1
            t_new = t_end if last else t + h
            while i < T and (t_eval[i] <= t_new or last):
                th = (t_eval[i] - t) / h if h > 0 else 1.0
                th2, th3 = th * th, th * th * th
                np.multiply(x, 2 * th3 - 3 * th2 + 1, out=xs)
                np.multiply(k1, (th3 - 2 * th2 + th) * h, out=tmp)
                xs += tmp
                np.multiply(x_new, 3 * th2 - 2 * th3, out=tmp)
                xs += tmp
                np.multiply(k4, (th3 - th2) * h, out=tmp)
                xs += tmp
                if observe(i, xs):
                    return {"nfev": nfev, "steps": steps, "rejected": rejected, "stopped_at": i}
                i += 1
            t = t_new
            x, x_new = x_new, x
            k1, k4 = k4, k1
            if steps % 8 == 0:
                refresh_scale()
            fac = 5.0 if en == 0.0 else 0.9 * en ** (-0.7 / 3.0) * err_old ** (0.4 / 3.0)
            h *= min(5.0, max(0.2, fac))
            err_old = max(en, 1e-4)
        else:
            rejected += 1
            h *= max(0.2, 0.9 * en ** (-1.0 / 3.0)) if math.isfinite(en) else 0.2
            if h <= 1e-14 * max(1.0, abs(t)):
                raise Diverged(f"the step size vanished at t = {t:.6g} s")
    return {"nfev": nfev, "steps": steps, "rejected": rejected}


def _block_atol(
    x0: np.ndarray, x_ref: np.ndarray | None, rtol: float, blocks: np.ndarray
) -> np.ndarray:
    """Absolute tolerance per state: ``rtol·10⁻³`` of its block's largest typical value (≥ 1).

    States that pass through zero (the chain's derivatives, the estimator's
    integral w) are held to this floor. The last block (w, the integral of the
    estimator's error, whose own error accumulates) gets 10⁻⁴: with 10⁻³ its
    error reached ~8e-5 of its scale against a tight solve.
    """
    top = block_magnitudes(x0, x_ref, blocks)
    factor = np.full(top.size, 1e-3)
    factor[-1] = 1e-4
    return rtol * (factor * top)[blocks]


def integrate_explicit(
    loop: ClosedLoop,
    x0: np.ndarray,
    t_eval: np.ndarray,
    *,
    rtol: float | None = None,
    atol: float | None = None,
    x_ref: np.ndarray | None = None,
    stop: Stop | None = None,
    progress: Progress | None = None,
    **_: Any,
) -> Integration:
    """Bogacki–Shampine 3(2) on the chain coordinates (scalar games) or the split system.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x0 : numpy.ndarray
        Initial state.
    t_eval : numpy.ndarray
        Output times.
    rtol : float, optional
        Relative tolerance (default :data:`EXPLICIT_RTOL`).
    atol : float, optional
        Absolute tolerance for every state; default per block, from ``x_ref``.
    x_ref : numpy.ndarray, optional
        Typical magnitudes of the states (for the per-block absolute tolerances).
    stop, progress : callable, optional
        See :mod:`dispatch.integrate.base`.
    **_
        Options of the other methods.

    Returns
    -------
    Integration
    """
    rtol = option("explicit_rtol") if rtol is None else rtol
    game = loop.game
    chain = None
    fallback = None
    if isinstance(loop, NetworkLoop):
        # ChainSystem holds each unit's own swing equation as its zero dynamics; a
        # network model couples them, so the split form (O(N) on one area) is used.
        fallback = f"network model {loop.network.model!r}: the chain form holds the paper's swing equations"
    elif (
        game.n_strategy == 1 and game.n_rows == 1 and game.n_aggregate == 1
        and not loop.layout.n_anchor  # the chain form holds no proximal anchors
    ):  # fmt: skip
        chain = ChainSystem(loop)
        # The chain form rests on the exactness of the wrapping; check it here.
        rng = np.random.default_rng(0)
        for x in (x0, x0 + rng.standard_normal(x0.size)):
            ref = loop.affine_split.rhs(x)
            X = chain.from_loop_state(x)
            got = chain.to_loop_state(X + chain.rhs(X))[0] - chain.to_loop_state(X)[0]
            if not np.allclose(
                got, ref, rtol=1e-6, atol=1e-6 * max(1.0, float(np.max(np.abs(ref))))
            ):
                chain = None
                break
    if chain is not None:
        fun, compiled = chain_function(chain)
        y0 = chain.from_loop_state(x0)
        yref = None if x_ref is None else chain.from_loop_state(x_ref)

        def to_state(y: np.ndarray) -> np.ndarray:
            return chain.to_loop_state(y)[0]

        form = "chain"
        blocks = np.repeat(np.arange(chain.nb), chain.B * chain.N)
    else:
        split = loop.affine_split
        y0, yref = x0, x_ref

        def fun(x: np.ndarray, out: np.ndarray) -> np.ndarray:
            out[:] = split.rhs(x)
            return out

        def to_state(y: np.ndarray) -> np.ndarray:
            return y

        form, compiled = "split", False
        blocks = loop.layout.blocks
    atol_v = _block_atol(y0, yref, rtol, blocks) if atol is None else np.full(y0.size, float(atol))
    states = np.empty((t_eval.size, x0.size))
    limit = option("blow_up") * (1.0 + float(np.max(np.abs(x0))))
    info: dict[str, Any] = {"done": 0}

    def observe(i: int, y: np.ndarray) -> bool:
        x = to_state(y)
        states[i] = x
        info["done"] = i + 1
        if not np.all(np.abs(x) < limit):
            info["diverged"] = (
                f"stopped at t = {t_eval[i]:.6g} s: the state exceeded {limit:.3g} in magnitude"
            )
            return True
        if i and progress is not None:
            progress(float(t_eval[i]))
        return bool(
            i and stop is not None and stop(t_eval[i : i + 1], states[i : i + 1]) is not None
        )

    try:
        with blas_threads():
            run = bs3(fun, y0, t_eval, rtol, atol_v, observe)
    except Diverged as exc:
        run = {"nfev": -1}
        info["diverged"] = str(exc)
    n = info["done"]
    stats: dict[str, Any] = {"method": "explicit", "scheme": "Bogacki-Shampine 3(2)", "form": form,
                             "compiled": form == "chain" and compiled,
                             "rtol": rtol, **{k: v for k, v in run.items() if k != "stopped_at"}}  # fmt: skip
    if "diverged" in info:
        stats["diverged"] = info["diverged"]
    if fallback is not None:
        stats["split_form_reason"] = fallback
    return Integration(t_eval[:n], states[:n], stats)


