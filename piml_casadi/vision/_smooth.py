"""Temporal smoothing of a deflection field: a Kalman filter and RTS smoother per point.

Each point's deflection follows a constant-velocity model with white acceleration noise (spectral
density ``q``; its RTS smoother is the cubic smoothing spline in time) or a constant-acceleration model
with white jerk (a quintic spline), and is observed with white noise (variance ``r``). Both noise
levels, and the model, are estimated from the data of each point by maximum likelihood: for a given ratio ``lambda = q / r`` the likelihood of the innovations is maximised
by a closed-form ``r``, so only ``lambda`` is searched (on a log grid refined by a parabola), for all
points at once. Masked entries are skipped by the filter and stay masked in the output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._errors import DataError
from ..field import DeflectionField

__all__ = ["SmoothingResult", "smooth_field"]


@dataclass(frozen=True, kw_only=True)
class SmoothingResult:
    """Outcome of :func:`smooth_field`.

    Attributes
    ----------
    field : DeflectionField
        The smoothed field (same mask as the input).
    measurement_std : ndarray (N,)
        Estimated observation noise standard deviation per point [m] (NaN where not smoothed).
    process_std : ndarray (N,)
        Estimated process noise intensity per point, ``sqrt(q)`` (white acceleration [m s^-1.5] or
        white jerk [m s^-2.5], by the point's model).
    model : tuple of str or None
        The state model used at each point ("velocity" or "acceleration"; None where not smoothed).
    """

    field: DeflectionField
    measurement_std: np.ndarray
    process_std: np.ndarray
    model: tuple


def _model(order: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition matrix and unit process-noise covariance of an integrated white-noise model.

    ``order`` 2: constant velocity, white acceleration; 3: constant acceleration, white jerk.
    """
    if order == 2:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
    else:
        F = np.array([[1.0, dt, dt**2 / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        Q = np.array(
            [
                [dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0],
                [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
                [dt**3 / 6.0, dt**2 / 2.0, dt],
            ]
        )
    return F, Q


def _filter(y: np.ndarray, m: np.ndarray, F: np.ndarray, Qb: np.ndarray, lam: np.ndarray, *, store: bool = False):
    """Kalman filter with r = 1 and q = lam for every column of ``y`` (shape (T, B)).

    Returns the concentrated quantities (sum of nu^2 / S, sum of log S, count) per column and, with
    ``store``, the filtered and predicted means and covariances.
    """
    T, B = y.shape
    k = F.shape[0]
    big = 1e6 * (np.nanvar(np.where(m, y, np.nan)) + 1.0) if m.any() else 1e6
    x = np.zeros((B, k))
    P = np.zeros((B, k, k))
    P[:, np.arange(k), np.arange(k)] = big
    n_upd = np.zeros(B, int)
    ssq = np.zeros(B)
    slog = np.zeros(B)
    cnt = np.zeros(B)
    if store:
        xf = np.zeros((T, B, k))
        Pf = np.zeros((T, B, k, k))
        xp = np.zeros((T, B, k))
        Pp = np.zeros((T, B, k, k))
    Q = lam[:, None, None] * Qb[None]
    for t in range(T):
        if t > 0:
            x = x @ F.T
            P = F[None] @ P @ F.T[None] + Q
        if store:
            xp[t], Pp[t] = x, P
        obs = m[t]
        S = P[:, 0, 0] + 1.0
        nu = np.where(obs, y[t] - x[:, 0], 0.0)
        K = P[:, :, 0] / S[:, None]
        # The first k updates of each point only initialise the diffuse state: not in the likelihood.
        use = obs & (n_upd >= k)
        ssq += np.where(use, nu * nu / S, 0.0)
        slog += np.where(use, np.log(S), 0.0)
        cnt += use
        n_upd += obs
        Kx = np.where(obs[:, None], K, 0.0)
        x = x + Kx * nu[:, None]
        P = P - Kx[:, :, None] * P[:, 0, :][:, None, :]
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        if store:
            xf[t], Pf[t] = x, P
    if store:
        return ssq, slog, cnt, (xf, Pf, xp, Pp)
    return ssq, slog, cnt, None


def _neg_loglik(ssq: np.ndarray, slog: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    n = np.maximum(cnt, 1.0)
    r = ssq / n
    return 0.5 * (n * np.log(np.maximum(r, 1e-300)) + slog + n)


def _fit_lambda(y: np.ndarray, m: np.ndarray, F: np.ndarray, Qb: np.ndarray, g: np.ndarray):
    """Per column: the maximum-likelihood log10(q / r) on grid ``g`` (parabola-refined) and its NLL."""
    G, B = g.size, y.shape[1]
    ssq, slog, cnt, _ = _filter(np.tile(y, (1, G)), np.tile(m, (1, G)), F, Qb, np.repeat(10.0**g, B))
    nll = _neg_loglik(ssq, slog, cnt).reshape(G, B)
    best = np.argmin(nll, axis=0)
    j = np.clip(best, 1, G - 2)
    cols = np.arange(B)
    f0, f1, f2 = nll[j - 1, cols], nll[j, cols], nll[j + 1, cols]
    denom = f0 - 2.0 * f1 + f2
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(denom > 0, 0.5 * (f0 - f2) / denom, 0.0)
    interior = (best > 0) & (best < G - 1)
    loglam = np.where(interior, g[j] + np.clip(off, -1.0, 1.0) * (g[1] - g[0]), g[best])
    return loglam, nll[best, cols]


def smooth_field(fld: DeflectionField, *, order: str = "auto", grid: np.ndarray | None = None) -> SmoothingResult:
    """Smooth each point's deflection over time with noise levels estimated from the data.

    Parameters
    ----------
    fld : DeflectionField
        The field; the spacing of ``t`` sets the time step.
    order : {"auto", "velocity", "acceleration"}
        State model: constant velocity with white acceleration, constant acceleration with white jerk,
        or per point the one of higher maximised likelihood (both have the same two parameters).
    grid : array_like, optional
        Candidate values of ``log10(q / r)``; default 36 values from -4 to 17 (covering both models'
        units, s^-3 and s^-5).

    Returns
    -------
    SmoothingResult

    Raises
    ------
    DataError
        If the field has fewer than 5 frames, its frames are not evenly spaced, or no point has 5 valid
        frames.

    Notes
    -----
    The smoother never fills masked entries: the output's mask is the input's. Points with fewer than 5
    valid frames are left as measured.
    """
    if order not in ("auto", "velocity", "acceleration"):
        raise DataError(f"`order` must be 'auto', 'velocity' or 'acceleration'; got {order!r}.")
    T, N = fld.s.shape
    if T < 5:
        raise DataError(f"Temporal smoothing needs at least 5 frames; the field has {T}.")
    dts = np.diff(fld.t)
    dt = float(np.median(dts))
    if np.any(np.abs(dts - dt) > 1e-6 * max(dt, 1e-12) + 1e-9):
        raise DataError("Temporal smoothing needs evenly spaced frames; select a contiguous range first.")
    m = np.asarray(fld.mask)
    scale = float(np.nanstd(fld.s)) if m.any() else 1.0
    scale = scale if scale > 0 else 1.0
    y = np.where(m, fld.s, 0.0) / scale
    ok = m.sum(axis=0) >= 5
    if not ok.any():
        raise DataError("No point has 5 or more valid frames; temporal smoothing is not possible.")
    g = np.linspace(-4.0, 17.0, 36) if grid is None else np.asarray(grid, dtype=float)
    yo, mo = y[:, ok], m[:, ok]
    orders = {"velocity": (2,), "acceleration": (3,), "auto": (2, 3)}[order]
    fits = {k: _fit_lambda(yo, mo, *_model(k, dt), g) for k in orders}
    if len(orders) == 2:
        use3 = fits[3][1] < fits[2][1]
    else:
        use3 = np.full(yo.shape[1], orders[0] == 3)
    xs_pos = np.zeros_like(yo)
    r = np.zeros(yo.shape[1])
    lam = np.zeros(yo.shape[1])
    for k in orders:
        sel = use3 if k == 3 else ~use3
        if not sel.any():
            continue
        F, Qb = _model(k, dt)
        lam_k = 10.0 ** fits[k][0][sel]
        ssq, _, cnt, store = _filter(yo[:, sel], mo[:, sel], F, Qb, lam_k, store=True)
        xf, Pf, xp, Pp = store
        # RTS backward pass (all covariances scale with r, which does not change the smoothed mean).
        xs = xf.copy()
        for t in range(T - 2, -1, -1):
            C = Pf[t] @ F.T[None] @ np.linalg.inv(Pp[t + 1])
            xs[t] = xf[t] + (C @ (xs[t + 1] - xp[t + 1])[..., None])[..., 0]
        xs_pos[:, sel] = xs[:, :, 0]
        r[sel] = ssq / np.maximum(cnt, 1.0)
        lam[sel] = lam_k
    s_new = np.array(fld.s, copy=True)
    s_new[:, ok] = np.where(mo, xs_pos * scale, np.nan)
    meas = np.full(N, np.nan)
    proc = np.full(N, np.nan)
    meas[ok] = np.sqrt(r) * scale
    proc[ok] = np.sqrt(r * lam) * scale
    models = np.full(N, None, dtype=object)
    models[ok] = np.where(use3, "acceleration", "velocity")
    meta = dict(fld.meta)
    prov = dict(meta.get("provenance", {}))
    prov["smoothing"] = {
        "method": "RTS smoother per point; noise levels by maximum likelihood",
        "model": [None if v is None else str(v) for v in models],
        "measurement_std_m": [None if not np.isfinite(v) else float(v) for v in meas],
        "process_noise": [None if not np.isfinite(v) else float(v) for v in proc],
    }
    meta["provenance"] = prov
    out = fld.replace(s=s_new, mask=m, meta=meta)
    return SmoothingResult(field=out, measurement_std=meas, process_std=proc, model=tuple(models.tolist()))
