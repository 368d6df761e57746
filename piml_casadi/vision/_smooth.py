"""Temporal smoothing of a deflection field: a Kalman filter and RTS smoother per point.

Each point's deflection follows a constant-velocity model with white acceleration noise (spectral
density ``q``) and is observed with white noise (variance ``r``); the RTS smoother of this model is the
cubic smoothing spline in time. Both noise levels are estimated from the data of each point by
maximum likelihood: for a given ratio ``lambda = q / r`` the likelihood of the innovations is maximised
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
        Estimated observation noise standard deviation per point [m].
    accel_std : ndarray (N,)
        Estimated white-acceleration noise intensity per point, ``sqrt(q)`` [m s^-1.5].
    """

    field: DeflectionField
    measurement_std: np.ndarray
    accel_std: np.ndarray


def _filter(y: np.ndarray, m: np.ndarray, dt: float, lam: np.ndarray, *, store: bool = False):
    """Kalman filter with r = 1 and q = lam for every column of ``y`` (shape (T, B)).

    Returns the concentrated quantities (sum of nu^2 / S, sum of log S, count) per column and, with
    ``store``, the filtered and predicted means and covariances.
    """
    T, B = y.shape
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Qb = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
    big = 1e6 * (np.nanvar(np.where(m, y, np.nan)) + 1.0) if m.any() else 1e6
    x = np.zeros((B, 2))
    P = np.zeros((B, 2, 2))
    P[:, 0, 0] = P[:, 1, 1] = big
    n_upd = np.zeros(B, int)
    ssq = np.zeros(B)
    slog = np.zeros(B)
    cnt = np.zeros(B)
    if store:
        xf = np.zeros((T, B, 2))
        Pf = np.zeros((T, B, 2, 2))
        xp = np.zeros((T, B, 2))
        Pp = np.zeros((T, B, 2, 2))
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
        # The first two updates of each point only initialise the diffuse state: not in the likelihood.
        use = obs & (n_upd >= 2)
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
        return ssq, slog, cnt, (xf, Pf, xp, Pp, F)
    return ssq, slog, cnt, None


def _neg_loglik(ssq: np.ndarray, slog: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    n = np.maximum(cnt, 1.0)
    r = ssq / n
    return 0.5 * (n * np.log(np.maximum(r, 1e-300)) + slog + n)


def smooth_field(fld: DeflectionField, *, grid: np.ndarray | None = None) -> SmoothingResult:
    """Smooth each point's deflection over time with noise levels estimated from the data.

    Parameters
    ----------
    fld : DeflectionField
        The field; its fps (or the spacing of ``t``) sets the time step.
    grid : array_like, optional
        Candidate values of ``log10(q / r)`` [s^-3]; default 30 values from -2 to 12.

    Returns
    -------
    SmoothingResult

    Raises
    ------
    DataError
        If a point has fewer than 5 valid frames, or the frames are not evenly spaced.

    Notes
    -----
    The smoother never fills masked entries: the output's mask is the input's.
    """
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
    counts = m.sum(axis=0)
    # Points observed in fewer than 5 frames cannot support a noise estimate; they are left as measured.
    ok = counts >= 5
    if not ok.any():
        raise DataError("No point has 5 or more valid frames; temporal smoothing is not possible.")
    g = np.arange(-2.0, 12.01, 14.0 / 29.0) if grid is None else np.asarray(grid, dtype=float)
    G = g.size
    yy = np.tile(y[:, ok], (1, G))
    mm = np.tile(m[:, ok], (1, G))
    lam = np.repeat(10.0**g, ok.sum())
    ssq, slog, cnt, _ = _filter(yy, mm, dt, lam)
    nll = _neg_loglik(ssq, slog, cnt).reshape(G, -1)
    best = np.argmin(nll, axis=0)
    # Parabolic refinement of log lambda around the grid minimum.
    j = np.clip(best, 1, G - 2)
    cols = np.arange(best.size)
    f0, f1, f2 = nll[j - 1, cols], nll[j, cols], nll[j + 1, cols]
    denom = f0 - 2.0 * f1 + f2
    step = g[1] - g[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(denom > 0, 0.5 * (f0 - f2) / denom, 0.0)
    loglam = np.where((best > 0) & (best < G - 1), g[j] + np.clip(off, -1.0, 1.0) * step, g[best])
    lam_ok = 10.0**loglam
    ssq, slog, cnt, store = _filter(y[:, ok], m[:, ok], dt, lam_ok, store=True)
    r = ssq / np.maximum(cnt, 1.0)
    xf, Pf, xp, Pp, F = store
    # RTS backward pass (covariances scale with r, which does not change the smoothed mean).
    xs = xf.copy()
    for t in range(T - 2, -1, -1):
        Pn = Pp[t + 1]
        C = Pf[t] @ F.T[None] @ np.linalg.inv(Pn)
        xs[t] = xf[t] + (C @ (xs[t + 1] - xp[t + 1])[..., None])[..., 0]
    s_new = np.array(fld.s, copy=True)
    s_new[:, ok] = np.where(m[:, ok], xs[:, :, 0] * scale, np.nan)
    meas = np.full(N, np.nan)
    acc = np.full(N, np.nan)
    meas[ok] = np.sqrt(r) * scale
    acc[ok] = np.sqrt(r * lam_ok) * scale
    meta = dict(fld.meta)
    prov = dict(meta.get("provenance", {}))
    prov["smoothing"] = {
        "method": "RTS smoother, constant-velocity model, per-point noise by maximum likelihood",
        "measurement_std_m": [None if not np.isfinite(v) else float(v) for v in meas],
        "accel_std": [None if not np.isfinite(v) else float(v) for v in acc],
    }
    meta["provenance"] = prov
    out = fld.replace(s=s_new, mask=m, meta=meta)
    return SmoothingResult(field=out, measurement_std=meas, accel_std=acc)
