"""The linear string fitted to the trajectories of a field, for each damping structure.

Least squares of the simulated against the observed deflection over all the frames, in ``T``, ``c``, the
body force and corrections to the first sine modes of the initial deflection and velocity (which start
from the field GP's estimate on the first frames). The flow of a linear string is linear, so each
trajectory is one eigendecomposition. This is the ``linear-wave`` baseline's fit, and where GP-dPHS takes
its damping from: over a window of frames the decay of the motion accumulates in the trajectories, while
in the derivative data the damping is a term of a few per cent of the accelerations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from .._errors import DataError
from ..field import DeflectionField
from ..pde import DAMPING_STRUCTURES, LinearDensity, StringPDE, linear_flow, sine_modes
from ._field_gp import FieldGP

__all__ = ["StringFit", "fit_linear_string"]


@dataclass(frozen=True)
class StringFit:
    """The trajectory fit of one damping structure.

    Attributes
    ----------
    damping : {"viscous", "structural"}
    tension, c, force : float
        ``T`` [m^2/s^2], the damping coefficient and the body force [m/s^2].
    rms : float
        RMS residual over the valid observations [m].
    """

    damping: str
    tension: float
    c: float
    force: float
    rms: float

    def to_dict(self) -> dict[str, float]:
        return {"tension": self.tension, "c": self.c, "force": self.force, "rms": self.rms}


def fit_linear_string(train: DeflectionField, *, grid: int = 31, n_modes: int = 4, state_window: int = 40,
                      structures: tuple[str, ...] = DAMPING_STRUCTURES,
                      field_gp_hyperparameters: dict | None = None) -> dict[str, StringFit]:
    """Fit the linear string to the trajectories of ``train`` for each damping structure.

    Parameters
    ----------
    train : DeflectionField
        Frames to fit (at least 10); its ``span`` holds the fixed ends.
    grid : int
        Method-of-lines nodes.
    n_modes : int
        Sine modes of the initial deflection and velocity corrected with ``T, c, force``.
    state_window : int
        First frames the field GP of the initial state is fitted on (a state at the window's start, so
        frames on one side only: 40 is 0.18 s at 226 fps).
    structures : tuple of str
        Damping structures to fit.
    field_gp_hyperparameters : dict, optional
        Hyperparameters of the initial state's field GP (:meth:`FieldGP.hyperparameters` of a field GP of
        the same obstacle); given, the field GP only conditions on the first frames instead of learning them.

    Returns
    -------
    dict
        ``{structure: StringFit}``.

    Raises
    ------
    DataError
        With fewer than 10 frames.
    """
    if train.n_frames < 10:
        raise DataError(f"A trajectory fit of the string needs at least 10 frames; got {train.n_frames}.")
    L = train.span_length
    z0 = train.span[0]
    nodes = np.linspace(0.0, L, grid)
    # The ends' zeros tell the initial state's field GP the boundary condition (no extrapolation to them).
    gp = FieldGP().fit(train.select_frames(0, min(train.n_frames, state_window)).with_fixed_ends(),
                       hyperparameters=field_gp_hyperparameters)
    s0 = gp.predict_grid([train.t[0]], nodes + z0)[0]
    v0 = gp.predict_grid([train.t[0]], nodes + z0, dt=1)[0]
    modes = sine_modes(nodes, (0.0, L), n_modes)  # (K, grid)
    interp = CubicSpline(nodes + z0, np.eye(grid), axis=0)(train.z)  # (N_obs, grid)
    t = train.t - train.t[0]
    obs, mask = train.s, train.mask
    # Initial tension from the dominant temporal frequency (mode 1: f = sqrt(T) / 2L).
    spec = np.abs(np.fft.rfft(np.where(mask, obs, 0.0), axis=0)).sum(axis=1)
    freqs = np.fft.rfftfreq(train.n_frames, float(np.median(np.diff(train.t))))
    T0 = (2 * L * freqs[1 + int(np.argmax(spec[1:]))]) ** 2
    n_valid = max(1, int(mask.sum()))
    scale = float(np.std(obs[mask])) if mask.any() else 1.0
    out = {}
    for damping in structures:
        c0 = 1e-2 if damping == "structural" else 0.5  # both about the recorded spring's first-mode decay

        def resid(th: np.ndarray, damping: str = damping) -> np.ndarray:
            T, c, force = np.exp(th[0]), np.exp(th[1]), th[2]
            pde = StringPDE(LinearDensity(T), grid=grid, length=L, damping=damping, c=c, force=force)
            A, b = linear_flow(pde)
            x0 = pde.state_from_deflection(s0 + th[3 : 3 + n_modes] @ modes, v0 + th[3 + n_modes :] @ modes)
            w, V = np.linalg.eig(A)
            xe = np.linalg.lstsq(A, -b, rcond=None)[0]  # equilibrium (A is singular along sum(q))
            try:
                coef = np.linalg.solve(V, x0 - xe)
            except np.linalg.LinAlgError:  # a trial at a critically damped mode: no eigenbasis
                return np.full(int(mask.sum()), 1e3 * scale)
            with np.errstate(over="ignore", invalid="ignore"):  # a trial step may make the flow unstable
                X = (np.exp(np.outer(t, w)) * coef) @ V.T + xe
            S = pde.deflection(X.real) @ interp.T
            r = (S - np.where(mask, obs, S))[mask]
            # A diverging trial is a large residual (the step is then rejected), not NaNs in the solver.
            return r if np.all(np.isfinite(r)) else np.full(r.size, 1e3 * scale)

        # The spectrum's peak is coarse (0.4 s of frames resolve 2.5 Hz at 4 Hz), and from a start with the
        # wrong frequency damping the swing away is the nearest descent: the fit then ends overdamped
        # (c ~ 1e10, a flat trajectory). So the start's tension is the best of a scan over frequencies
        # 0.5 to 2 times the peak, each with the initial damping.
        def start(T: float) -> np.ndarray:
            return np.concatenate([[np.log(T), np.log(c0), 0.0], np.zeros(2 * n_modes)])

        T_start = min(T0 * np.geomspace(0.25, 4.0, 41), key=lambda T: float(np.sum(resid(start(T)) ** 2)))
        res = least_squares(resid, start(T_start), method="lm", max_nfev=400)
        out[damping] = StringFit(damping=damping, tension=float(np.exp(res.x[0])), c=float(np.exp(res.x[1])),
                                 force=float(res.x[2]), rms=float(np.sqrt(2 * res.cost / n_valid)))
    return out
