"""The derivative data GP-dPHS learns from: the field GP's posterior of p, q and their time derivatives."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..pde import sine_modes
from ._field_gp import FieldGP

__all__ = ["DerivativeData"]


@dataclass(frozen=True, eq=False)
class DerivativeData:
    """Derivative data on ``n_slices x n_nodes`` points from a field GP.

    Attributes hold arrays of shape ``(n_slices, n_nodes)``: ``p``, ``q``, ``p_t``, ``q_t`` and the
    posterior variances ``var_p_t``, ``var_q_t``, ``var_p``; ``t`` (n_slices,) and ``z`` (n_nodes,).
    """

    t: np.ndarray
    z: np.ndarray
    p: np.ndarray
    q: np.ndarray
    p_t: np.ndarray
    q_t: np.ndarray
    var_p_t: np.ndarray
    var_q_t: np.ndarray
    var_p: np.ndarray

    n_modes: int | None = None

    @classmethod
    def from_field_gp(cls, gp: FieldGP, t: np.ndarray, z: np.ndarray, *, span: tuple[float, float] | None = None,
                      modal_share: float = 1.0) -> DerivativeData:
        """Derivative data at the times ``t`` and positions ``z``.

        With ``modal_share < 1`` the means are those of the field GP's posterior reconstructed in the
        fewest sine modes ``sin(n pi (z - a) / (b - a))`` of the fixed-end ``span = (a, b)`` that carry
        ``modal_share`` of its variance at the times ``t`` (see :class:`GPdPHSConfig`); the variances
        stay the field GP's own.
        """
        p, var_p = gp.predict_grid(t, z, dt=1, return_var=True)
        p_t, var_p_t = gp.predict_grid(t, z, dt=2, return_var=True)
        q_t, var_q_t = gp.predict_grid(t, z, dt=1, dz=1, return_var=True)
        if modal_share >= 1.0 or span is None:
            q = gp.predict_grid(t, z, dz=1)
            return cls(t=t, z=z, p=p, q=q, p_t=p_t, q_t=q_t, var_p_t=var_p_t, var_q_t=var_q_t, var_p=var_p)
        z_fit = np.linspace(z[0], z[-1], 4 * z.size)  # where the field GP interpolates
        pinv = np.linalg.pinv(sine_modes(z_fit, span, z.size // 2).T)
        coef = {o: gp.predict_grid(t, z_fit, dt=o) @ pinv.T for o in (0, 1, 2)}  # (slices, modes)
        share = np.cumsum(np.sum(coef[0] ** 2, axis=0)) / np.sum(coef[0] ** 2)
        n = int(np.searchsorted(share, modal_share) + 1)
        phi, dphi = sine_modes(z, span, n).T, sine_modes(z, span, n, derivative=1).T
        c0, c1, c2 = (coef[o][:, :n] for o in (0, 1, 2))
        return cls(t=t, z=z, p=c1 @ phi.T, q=c0 @ dphi.T, p_t=c2 @ phi.T, q_t=c1 @ dphi.T,
                   var_p_t=var_p_t, var_q_t=var_q_t, var_p=var_p, n_modes=n)
