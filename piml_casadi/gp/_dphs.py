"""GP-dPHS: one Gaussian process on the energy density h(p, q), constrained by the string's dPHS.

Form used: the **discrete operator form**. Derivative data come from a
:class:`FieldGP` on s(t, z): at ``n_slices`` times and ``n_nodes`` evenly spaced positions (the
paper's augmentation ``N_e >> N_z``) we take the closed-form posterior means

    p = s_t,  q = s_z,  p_t = s_tt,  q_t = s_tz,

reconstructed in the leading sine modes of the fixed-end span (``GPdPHSConfig.modal_share``).
The GP on ``h`` has the prior mean of a linear string, ``p^2 / 2 + T q^2 / 2``, with ``T`` learned.

At each interior node the dPHS with second-order central differences ``D`` reads

    q_t = D e_p,       p_t = D e_q + c S e_p,

with ``e = grad h(p, q)`` at the nodes and ``S = -I`` (viscous damping, ``(R e)_p = c e_p``) or
``S = d2/dz2`` (structural damping, ``(R e)_p = -c d2/dz2 e_p``). With ``h ~ GP(0, k_SE)`` the gradients
at all nodes are jointly Gaussian with the gradient-gradient kernel ``d_x d_x'^T k``, so the data are
``y = M(c) g + noise`` and ``Cov(y) = M K_gg M^T + Sigma``: the physics-informed kernel
``(J - R) d_x k d_x'^T (J - R)^T`` in discrete form. Why this form: it needs only second derivatives of
``k`` (the local form needs fourth), it uses the same operator as the forecasting solver, and ``c``
enters ``M`` linearly, so it can be one more kernel hyperparameter learned by the marginal likelihood
(``GPdPHSConfig.dissipation="evidence"``); by default it is held at the value of the linear string
fitted to the training frames' trajectories, which also chooses the structure (see the config).
``Sigma`` is the field GP's posterior covariance of the derived values (its marginal variances, or with
``GPdPHSConfig.data_covariance="joint"`` their dense joint covariance) plus a learned noise per equation.

With the joint covariance the rows are projected onto the subspace the data live in: per slice, the
``q_t``, ``p_t`` and kinematic rows are replaced by their coordinates ``Q_i^T`` in an orthonormal basis
``Q_i`` of the node values the modal data can take (:func:`~piml_casadi.gp._data.row_bases`; two sine
modes give six coordinates per slice instead of 56 node values), so the data are the modal
coefficients with their joint covariance and the model is ``Q^T M g + noise``; the gauge row is kept.
Why: the modal data lie exactly in the kept modes and their covariance says so, while ``D e_q`` of a
nonlinear ``e_q`` has components outside them; on the node values only the white noise per group could
take those, and that contradiction decided the evidence (length scales on their bounds, ``c`` near
1e-4 on the simulated string). In the coordinates those components are simply not observed, which is
what the data say: with structural damping the fit on the simulated string (seeds 0-2, 30 x 20) gives
``c`` = 0.024 / 0.020 / 0.023 (true 0.0224), and on seeds 0 and 1 a gradient posterior about 2.4 times
wider than the independent one. Chosen over a correlated discrepancy on the node rows (not tried) as
the smaller change that removes the contradiction itself; it is not the default (see
``GPdPHSConfig.data_covariance``). With ``"independent"`` (or a nodal basis, which spans its rows) the
projection is the identity.

Hyperparameters (``sigma_f2``, the two length scales, the noise levels, ``T``, the body force and, with
``dissipation="evidence"``, ``c = exp(log c) >= 0``; ``c >= 0`` keeps the model passive) minimise the negative log
marginal likelihood with L-BFGS (scipy) with the analytic gradient of the evidence, jitter on the
diagonal.

Posterior (with ``M`` the design's rows, projected or not: the mean, variances, samples and model
files all use the same design): ``alpha = C^-1 y``, ``beta = M^T alpha``; the mean density is the closed-form expansion
``mu_h(x) = sum_i k(x, x_i) (x - x_i)^T Lambda^-1 beta_i`` (:class:`SEGradientExpansion`), its
variance ``sigma_f2 - k_hy C^-1 k_hy^T`` with ``k_hy = M d_x' k(x, X)``. Pathwise samples
``h0 + k_hy C^-1 (y - eps - M grad h0(X))`` with ``h0`` a random-Fourier-feature prior draw and
``eps ~ N(0, Sigma)`` are again closed form (:class:`SampleDensity`). ``h`` is identified up to an additive constant.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.linalg import cho_solve
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from .._errors import ConfigError, DataError
from ..field import DeflectionField
from ..pde import DAMPING_STRUCTURES, StringPDE
from ._data import DerivativeData
from ._expansion import RandomFourierFunction, SampleDensity, SEGradientExpansion
from ._field_gp import FieldGP, FieldGPConfig
from ._string_fit import fit_linear_string
from ._optimizer import OptimizerStatus, warn_if_not_converged

__all__ = ["GPdPHS", "GPdPHSConfig"]

DampingChoice = Literal["auto", "viscous", "structural"]
PriorMean = Literal["linear-string", "zero"]
DataCovariance = Literal["joint", "independent"]
Dissipation = Literal["trajectory", "evidence"]
_NOISE_NAMES = ("log_n_qt", "log_n_pt", "log_n_v")


@dataclass(frozen=True, kw_only=True)
class GPdPHSConfig:
    """Options of :class:`GPdPHS`.

    Parameters
    ----------
    damping : {"auto", "viscous", "structural"}
        Damping structure; ``"auto"`` chooses between the two (see ``dissipation``).
    dissipation : {"trajectory", "evidence"}
        Where the damping comes from. ``"trajectory"``: the structure (with ``damping="auto"``) and ``c``
        of the linear string fitted to the training frames' trajectories
        (:func:`~piml_casadi.gp.fit_linear_string`; the structure of the smaller residual), ``c`` then held
        there in the evidence while the other hyperparameters are learned. ``"evidence"``: ``c`` is a
        hyperparameter of the evidence and ``"auto"`` keeps the structure of the higher evidence. Why
        trajectories: the damping is a term of a few per cent of the accelerations, below the field GP's
        bias in them, while over the window its decay accumulates in the motion. On 0.7 s of the
        simulated string the trajectory fit finds the true structure, viscous or structural, on every
        seed tested (``tests/test_identification.py``); the evidence chooses structural for a viscous
        string too, and does so as well with ``c`` fixed at the trajectory values. Where the two structures
        forecast alike (the recorded spring's weak second mode decays the same under both) the choice
        matters little and may differ between windows.
    n_slices : int
        Number of time instants (evenly spread over the training frames) that supply derivative data.
    n_opt_slices : int
        Number of those slices (evenly chosen) on which the hyperparameters are optimised; the posterior
        then conditions on all ``n_slices``. The derivative data are highly redundant, and the evidence
        of a dozen slices already pins six hyperparameters, at a fraction of the cost.
    n_nodes : int
        Number of evenly spaced positions per time instant (including the ends) for the operator.
    end_margin : float
        Fraction of the length left out of the derivative data at each end (0 uses the whole span). The
        operator rows are local, so they hold on any sub-interval; leaving the ends out helps when the
        observed ends are not the true clamps (tracked ends at the image border, say).
    modal_share : float
        Share of the field's variance kept in the derivative data: they are taken from the field GP's
        posterior reconstructed in the fewest sine modes of the fixed-end span carrying this share
        (1.0 keeps the pointwise posterior). Why: the SE time kernel shrinks the accelerations of the
        weak higher modes much more than their curvatures (their frequencies lie where its spectrum
        is small), and that mismatch biases the learned stiffness low, by 10-20 % on the shared
        recordings. The modes left out carry well under 1 % of the motion there (the first two carry
        99.8 to 99.9 %), and the learned density, being local, applies to every mode of the forecast.
    edge_frames : int
        Frames skipped at each end of the training window, where the field GP's derivatives are least
        certain.
    max_iter : int
        L-BFGS iterations for the marginal likelihood.
    n_features : int
        Random Fourier features per pathwise sample.
    jitter : float
        Relative jitter added to the Gram diagonal.
    prior_mean : {"linear-string", "zero"}
        Prior mean of ``h``. ``"linear-string"``: ``p^2 / 2 + T q^2 / 2`` with the tension ``T > 0`` a
        hyperparameter learned by the marginal likelihood with the others, so the GP models the
        departure from a linear string and, away from the data, the density falls back to the linear
        string instead of to zero stress (an SE GP reverts to its mean outside the visited region, and
        a forecast or a clamped end regularly visits strains the training data did not). ``"zero"``: the
        plain zero-mean GP.
    data_covariance : {"joint", "independent"}
        Covariance of the derivative data in the evidence and the posterior. ``"joint"``: the field GP's
        dense joint posterior covariance of all derived values (across nodes, slices and the orders
        ``p``, ``p_t``, ``q_t``; see :class:`DerivativeData`). ``"independent"``: only its marginal
        variances, on the diagonal. Why joint: the ~1700 derived values of one field GP are strongly
        correlated (neighbouring nodes and slices read the same few observations through a smooth
        kernel, and the modal data of a slice are a handful of coefficients), so treating them as
        independent counts the same information hundreds of times and makes the posterior over ``h``
        far too narrow. With ``"joint"`` the rows are observed in the coordinates of the data's modal
        subspace (see the module docstring). The default is ``"independent"`` because ``"joint"``, so
        projected, forecast worse on the paper windows of the shared recordings and on the simulated
        string when the two were compared on the forecast-accuracy protocol, and on small
        designs (10 slices x 12 nodes) the evidence switches the GP off (``sigma_f2`` and ``l_q`` on their
        bounds; the nonlinear part of the momentum rows is no larger than the learned noise that takes up
        the field GP's bias in the accelerations), which leaves a confident linear string that misses
        the true gradient.
    field_gp : FieldGPConfig
        Options of the field GP that supplies the derivative data.
    """

    damping: DampingChoice = "auto"
    dissipation: Dissipation = "trajectory"
    n_slices: int = 30
    n_opt_slices: int = 15
    n_nodes: int = 20
    edge_frames: int = 3
    end_margin: float = 0.0
    modal_share: float = 0.995
    max_iter: int = 200
    n_features: int = 500
    jitter: float = 1e-8
    prior_mean: PriorMean = "linear-string"
    data_covariance: DataCovariance = "independent"
    field_gp: FieldGPConfig = FieldGPConfig()

    def __post_init__(self) -> None:
        if self.damping not in ("auto",) + DAMPING_STRUCTURES:
            raise ConfigError(f"`damping` must be 'auto', 'viscous' or 'structural'; got {self.damping!r}.")
        if self.dissipation not in ("trajectory", "evidence"):
            raise ConfigError(f"`dissipation` must be 'trajectory' or 'evidence'; got {self.dissipation!r}.")
        if self.n_slices < 2:
            raise ConfigError(f"`n_slices` must be >= 2; got {self.n_slices}.")
        if not (2 <= self.n_opt_slices):
            raise ConfigError(f"`n_opt_slices` must be >= 2; got {self.n_opt_slices}.")
        if self.n_nodes < 5:
            raise ConfigError(f"`n_nodes` must be >= 5 (central differences need interior nodes); got {self.n_nodes}.")
        if not (0.0 < self.modal_share <= 1.0):
            raise ConfigError(f"`modal_share` must be in (0, 1]; got {self.modal_share}.")
        if not (0.0 <= self.end_margin < 0.5):
            raise ConfigError(f"`end_margin` must be in [0, 0.5); got {self.end_margin}.")
        if self.edge_frames < 0:
            raise ConfigError(f"`edge_frames` must be >= 0; got {self.edge_frames}.")
        if self.max_iter < 1:
            raise ConfigError(f"`max_iter` must be >= 1; got {self.max_iter}.")
        if self.n_features < 10:
            raise ConfigError(f"`n_features` must be >= 10; got {self.n_features}.")
        if self.prior_mean not in ("linear-string", "zero"):
            raise ConfigError(f"`prior_mean` must be 'linear-string' or 'zero'; got {self.prior_mean!r}.")
        if self.data_covariance not in ("joint", "independent"):
            raise ConfigError(f"`data_covariance` must be 'joint' or 'independent'; got {self.data_covariance!r}.")
        if not (0 <= self.jitter < 1e-2):
            raise ConfigError(f"`jitter` must be in [0, 1e-2); got {self.jitter}.")


# eq=False on the dataclasses holding arrays: a generated __eq__ would compare arrays elementwise and
# fail on the truth value, and frozen with eq would try to hash them.
@dataclass(frozen=True, kw_only=True, eq=False)
class _Design:
    """The linear-Gaussian observation model of one damping structure on some time slices.

    The data are ``y = M(c) g + noise`` with ``g`` the gradients ``(e_p, e_q)`` of ``h`` at the points
    ``X``, interleaved (``e_p`` of point 0, ``e_q`` of point 0, ``e_p`` of point 1, ...), and the rows
    grouped by equation. Built by :meth:`GPdPHS._design` only (the jitter is set afterwards with
    :func:`dataclasses.replace`, since it is probed on the design itself).

    Attributes
    ----------
    damping : {"viscous", "structural"}
        Damping structure of the operator.
    slices : ndarray of int (s,)
        Indices of the time slices of :class:`DerivativeData` whose data it holds.
    M0, M1 : scipy.sparse.csr_matrix (rows, 2 n)
        Operator ``M(c) = M0 + c M1``: ``M0`` the lossless balance equations, the kinematic rows and the
        gauge row, ``M1`` the damping operator ``S`` in the momentum rows; with ``data_covariance="joint"``
        each slice's rows of each equation in the coordinates of the data's row bases (see the module).
    X : ndarray (n, 2)
        Gradient points ``(p, q)``: every node of every slice, slice by slice, then the gauge point ``(0, 0)``.
    y : ndarray (rows,)
        Data, grouped: ``q_t`` and then ``p_t`` at the interior nodes of every slice, ``p`` at every node
        of every slice (or their coordinates, with ``"joint"``), then the gauge value 0.
    var : ndarray (rows,)
        Diagonal part of the data covariance: the field GP's marginal posterior variance of each datum
        with ``data_covariance="independent"``, zero with ``"joint"`` (and for the gauge).
    factor : ndarray (rows, r)
        Factor of the dense part of the data covariance, ``Sigma_data = factor factor^T``: the field GP's
        joint posterior covariance of the data with ``"joint"``, ``r = 0`` with ``"independent"``.
    sigma_data : ndarray (rows, rows)
        ``factor factor^T``, formed once (every evidence evaluation adds it).
    groups : ndarray of int (rows,)
        Equation group of each row (0: ``q_t``, 1: ``p_t``, 2: kinematic, 3: gauge), each with its noise.
    force_dir : ndarray (rows,)
        Rows the body force enters: ``y + g force_dir`` is what ``M g`` explains (on the nodal ``p_t``
        rows the projection ``Q_pt Q_pt^T 1`` of a uniform force onto the node values the data can take,
        on their coordinates ``Q_pt^T 1``, 0 elsewhere).
    mp, mq : ndarray (2 n,)
        Gradients of the prior mean's two terms at ``X``, interleaved like ``g``: ``(p, 0)`` and ``(0, q)``,
        so that the prior-mean gradient is ``mp + T mq``.
    prior : bool
        Whether ``h`` has the linear-string prior mean (its tension is then a hyperparameter).
    gauge_var : float
        Fixed noise variance of the gauge row.
    jitter : float
        Absolute jitter added to the covariance diagonal.
    """

    damping: str
    slices: np.ndarray
    M0: sparse.csr_matrix
    M1: sparse.csr_matrix
    X: np.ndarray
    y: np.ndarray
    var: np.ndarray
    factor: np.ndarray
    sigma_data: np.ndarray
    groups: np.ndarray
    force_dir: np.ndarray
    mp: np.ndarray
    mq: np.ndarray
    prior: bool
    gauge_var: float
    jitter: float


@dataclass(frozen=True, kw_only=True, eq=False)
class _StructureFit:
    """The fit of one damping structure.

    Attributes
    ----------
    design : _Design
        The posterior design (all slices).
    theta : ndarray (9,)
        Hyperparameters at the optimum (see :meth:`GPdPHS._nll`).
    nll : float
        Negative log marginal likelihood at the optimum, on the optimisation slices.
    post : dict
        The posterior pieces :meth:`GPdPHS._nll` returns without gradient.
    status : OptimizerStatus
        How the optimiser ended.
    """

    design: _Design
    theta: np.ndarray
    nll: float
    post: dict
    status: OptimizerStatus

    @property
    def c(self) -> float:
        """The damping coefficient at the optimum."""
        return float(np.exp(self.theta[3]))


def _grad_gram(X: np.ndarray, sf2: float, lengthscales: np.ndarray, parts: bool = False):
    """Gradient-gradient SE kernel ``d_x d_x'^T k`` for all point pairs, (2n, 2n), interleaved (e_p, e_q).

    With ``parts`` also returns the pieces the evidence gradient reuses: the (n, 2, n, 2) blocks, the
    kernel values, differences ``r``, ``lambda r`` and ``lambda = 1 / l^2``.
    """
    lam = 1.0 / np.asarray(lengthscales, dtype=float) ** 2
    r = X[:, None, :] - X[None, :, :]
    k = sf2 * np.exp(-0.5 * np.einsum("ijd,d->ij", r * r, lam))
    lr = r * lam
    n = X.shape[0]
    B = np.empty((n, 2, n, 2))
    for cc in range(2):
        for dd in range(2):
            B[:, cc, :, dd] = ((lam[cc] if cc == dd else 0.0) - lr[..., cc] * lr[..., dd]) * k
    K = B.reshape(2 * n, 2 * n)
    return (K, (B, k, r, lr, lam)) if parts else K


def _grad_cross(x: np.ndarray, X: np.ndarray, sf2: float, lengthscales: np.ndarray) -> np.ndarray:
    """``Cov(g(x_i), g(X_j))`` of the SE gradients at two point sets, (2m, 2n), interleaved (e_p, e_q).

    ``d_x d_x'^T k = (Lambda - Lambda r r^T Lambda) k(x, x')`` with ``r = x - x'`` and ``Lambda = diag(1 / l^2)``.
    """
    lam = 1.0 / np.asarray(lengthscales, dtype=float) ** 2
    r = x[:, None, :] - X[None, :, :]
    k = sf2 * np.exp(-0.5 * np.einsum("ijd,d->ij", r * r, lam))
    lr = r * lam
    B = (np.diag(lam)[None, :, None, :] - np.einsum("ijc,ijd->icjd", lr, lr)) * k[:, None, :, None]
    return B.reshape(2 * x.shape[0], 2 * X.shape[0])


def _group_order(s: int, sizes: tuple[int, int, int]) -> np.ndarray:
    """Row permutation from per-slice blocks ``[q_t; p_t; v]`` (``sizes`` rows each) to grouped
    ``[all q_t; all p_t; all v]``."""
    base = np.arange(s)[:, None] * sum(sizes)
    starts = np.cumsum((0,) + tuple(sizes[:2]))
    return np.concatenate([(base + a + np.arange(k)).ravel() for a, k in zip(starts, sizes)])


def _operators(n_nodes: int, dz: float, damping: str) -> tuple[np.ndarray, np.ndarray]:
    """Central difference ``D`` and damping operator ``S`` (rows: interior nodes, columns: all nodes)."""
    ni = n_nodes - 2
    D = np.zeros((ni, n_nodes))
    S = np.zeros((ni, n_nodes))
    for r in range(ni):
        j = r + 1
        D[r, j - 1], D[r, j + 1] = -0.5 / dz, 0.5 / dz
        if damping == "viscous":
            S[r, j] = -1.0
        else:
            S[r, j - 1], S[r, j], S[r, j + 1] = 1.0 / dz**2, -2.0 / dz**2, 1.0 / dz**2
    return D, S


class GPdPHS:
    """Gaussian-process distributed port-Hamiltonian model of a string-like obstacle.

    Parameters
    ----------
    config : GPdPHSConfig, optional
        Options; see :class:`GPdPHSConfig`.

    Attributes
    ----------
    damping_ : str
        Selected damping structure.
    c_ : float
        Learned damping coefficient (>= 0).
    evidence_ : dict
        ``{structure: {"nll": ..., "c": ...}}`` for every structure whose evidence was optimised (with
        ``dissipation="trajectory"`` the selected one only).
    trajectory_fit_ : dict or None
        With ``dissipation="trajectory"``: ``{structure: {"tension", "c", "force", "rms"}}``, the linear
        string's trajectory fit of each structure considered (the selected one has the smallest ``rms``
        and gives ``c_``); None otherwise.
    sigma_f2_, lengthscales_, noise_var_ :
        Learned kernel hyperparameters (``lengthscales_ = (l_p, l_q)``, ``noise_var_ = (q_t, p_t, v)``:
        one noise variance per equation group).
    force_ : float
        Learned constant body force in the momentum balance (an acceleration [m/s^2]).
    prior_tension_ : float
        Tension ``T`` of the prior mean (0 for ``prior_mean="zero"``).
    nll_ : float
        Negative log marginal likelihood of the selected structure at the optimum.
    optimizer_success_ : bool
        Whether L-BFGS converged for the selected structure. When it did not (for any structure fitted)
        :meth:`fit` warns with :class:`~piml_casadi.gp.ConvergenceWarning`; a stop at ``max_iter`` is a
        non-convergence too. Not stored in model files.
    optimizer_message_ : str
        The optimiser's reason for stopping, for the selected structure. Not stored in model files.
    optimizer_iterations_ : int
        L-BFGS iterations run for the selected structure. Not stored in model files.
    jitter_ : float
        Absolute jitter added to the Gram diagonal.
    mean_ : SEGradientExpansion
        Posterior-mean energy density (closed form).
    field_gp_ : FieldGP
        The field GP that supplied the derivative data. Not stored in model files.
    length_ : float
        Length of the obstacle [m].
    z0_ : float
        Position of the field's first point [m].
    data_ : DerivativeData
        The derivative data the model was conditioned on. Not stored in model files.
    field_noise_ : dict
        The field GP's noise, for a state estimator that reads the same kind of measurements:
        ``{"noise_var": ..., "frame_noise_var": ..., "lengthscale_z": ...}`` (floats): the white noise
        variance per observation [m^2], the variance of the frame noise [m^2] (0 when it was not
        learned) and the spatial length scale [m] of the field GP, which the frame noise shares
        (``frame_noise_var exp(-dz^2 / 2 lengthscale_z^2)`` within one frame, white in time).
    provenance_ : dict
        Only on a model read by :func:`~piml_casadi.gp.load_model`: the provenance given to
        :func:`~piml_casadi.gp.save_model`.

    Notes
    -----
    A model read by :func:`~piml_casadi.gp.load_model` has every attribute above (``field_noise_`` too) but
    ``field_gp_`` and
    ``data_``, which need the training field, and the ``optimizer_*`` attributes, which describe the fit
    rather than the model; it predicts, samples and exports exactly as the fitted one.
    """

    def __init__(self, config: GPdPHSConfig | None = None) -> None:
        self.config = config or GPdPHSConfig()

    # ------------------------------------------------------------------ fitting
    def fit(self, field: DeflectionField, *, field_gp: FieldGP | None = None) -> GPdPHS:
        """Learn the posterior over ``h`` (and ``c``, and the damping structure) from a field.

        Parameters
        ----------
        field : DeflectionField
            Training frames.
        field_gp : FieldGP, optional
            An already fitted field GP of ``field`` (saves refitting it).

        Returns
        -------
        GPdPHS
            ``self``.

        Raises
        ------
        DataError
            If the field has too few frames for the configuration, or a covariance matrix is not positive
            definite.

        Warns
        -----
        ConvergenceWarning
            If L-BFGS did not converge for a damping structure (or for the field GP, when it is fitted
            here); see ``optimizer_success_``.
        """
        with threadpool_limits(1):  # BLAS threads oversubscribe badly when the other core is busy
            statuses = self._fit(field, field_gp)
        # Every structure fitted is reported: with damping="auto" the rejected one's evidence decided the
        # choice, so its optimum matters as much as the selected one's.
        for s, status in statuses.items():
            chosen = "" if s == self.damping_ else ", not selected"
            warn_if_not_converged(status, f"The GP-dPHS hyperparameter fit ({s} damping{chosen})",
                                  "GPdPHSConfig.max_iter", self.config.max_iter, stacklevel=2)
        return self

    def _fit(self, field: DeflectionField, field_gp: FieldGP | None) -> dict[str, OptimizerStatus]:
        cfg = self.config
        if field.n_frames < 2 * cfg.edge_frames + cfg.n_slices // 2 + 2:
            raise DataError(
                f"GP-dPHS needs more frames than {field.n_frames} for {cfg.n_slices} slices with "
                f"{cfg.edge_frames} edge frames; give more training frames or lower `n_slices`."
            )
        # Pinned columns (fixed ends by construction) are a boundary condition, not measurements: fitted,
        # they contradict the frame noise (exactly zero there) and bias the strain next to the ends, which
        # the forecast is most sensitive to (on the shared recordings the learned tension dropped by half).
        measured = field.without_pinned()
        self.field_gp_ = field_gp if field_gp is not None else FieldGP(cfg.field_gp).fit(measured)
        gp = self.field_gp_
        self.field_noise_ = {"noise_var": float(gp.noise_var_),
                             # the 1e-300 floor of the optimiser stands for "no frame noise"
                             "frame_noise_var": float(gp.frame_noise_var_) if gp.frame_noise_var_ > 1e-200 else 0.0,
                             "lengthscale_z": float(gp.lengthscales_[1])}
        self.length_ = field.length
        self.z0_ = float(field.z[0])
        e = cfg.edge_frames
        t_sl = np.linspace(field.t[e], field.t[field.n_frames - 1 - e], cfg.n_slices)
        margin = cfg.end_margin * field.length
        seen = field.z[measured.mask.any(axis=0)]  # derivative data only where the field GP interpolates
        z_n = np.linspace(max(field.z[0] + margin, seen[0]), min(field.z[-1] - margin, seen[-1]), cfg.n_nodes)
        self.data_ = DerivativeData.from_field_gp(self.field_gp_, t_sl, z_n, span=(field.z[0], field.z[-1]),
                                                  modal_share=cfg.modal_share)
        structures = DAMPING_STRUCTURES if cfg.damping == "auto" else (cfg.damping,)
        if cfg.dissipation == "trajectory":
            traj = fit_linear_string(field, structures=structures)
            self.trajectory_fit_ = {s: f.to_dict() for s, f in traj.items()}
            best = min(traj, key=lambda s: traj[s].rms)
            fits = {best: self._fit_structure(best, c=traj[best].c)}
        else:
            self.trajectory_fit_ = None
            fits = {s: self._fit_structure(s) for s in structures}
            best = min(fits, key=lambda s: fits[s].nll)
        self.evidence_ = {s: {"nll": f.nll, "c": f.c} for s, f in fits.items()}
        self._set_posterior(best, fits[best])
        return {s: f.status for s, f in fits.items()}

    def _design(self, damping: str, slices: np.ndarray, *, prior: bool, gauge_var: float | None = None,
                jitter: float = 0.0) -> _Design:
        """The :class:`_Design` of ``damping`` on the derivative data of the time slices ``slices``.

        Rows, per time slice: ``q_t = D e_p`` and ``p_t = D e_q + c S e_p - g`` at the interior nodes, and
        the kinematic relation ``e_p = s_t = p`` at every node (unit mass density: the velocity is the
        effort of the momentum). The last pins the p-dependence of ``h``, which the balance equations
        alone leave free up to ``h + a p``, and carries the fixed-end condition ``e_p = 0`` at the ends.
        ``g`` is a constant body force (gravity, entering through the input port), which makes the
        static sag of a hanging obstacle part of the model rather than an error. With
        ``data_covariance="joint"`` each slice's rows of each equation are their coordinates ``Q_i^T`` in
        the data's row bases (:attr:`DerivativeData.row_bases`), the data likewise.

        ``gauge_var`` left out is set from these slices' data; the posterior design is given the one of
        the optimisation design, so that the posterior is the model whose evidence was optimised.
        """
        d = self.data_
        n = d.z.size
        s = slices.size
        ni = n - 2
        dz = float(d.z[1] - d.z[0])
        D, S = (sparse.csr_matrix(A) for A in _operators(n, dz, damping))
        ep = sparse.csr_matrix((np.ones(n), (np.arange(n), 2 * np.arange(n))), shape=(n, 2 * n))
        eq = sparse.csr_matrix((np.ones(n), (np.arange(n), 2 * np.arange(n) + 1)), shape=(n, 2 * n))
        zero = sparse.csr_matrix((ni, 2 * n))
        blk0 = sparse.vstack([D @ ep, D @ eq, ep])  # per slice: [q_t; p_t; v] rows
        blk1 = sparse.vstack([zero, S @ ep, sparse.csr_matrix((n, 2 * n))])
        joint = self.config.data_covariance == "joint"
        # The joint design observes each slice's rows in the subspace its data live in (see GPdPHSConfig):
        # the coordinates Q_i^T of the q_t, p_t and v rows, with Q_i the data's orthonormal row bases.
        Qs = d.row_bases if joint else (np.eye(ni), np.eye(ni), np.eye(n))
        proj = sparse.block_diag([Q.T for Q in Qs], format="csr")
        sizes = tuple(Q.shape[1] for Q in Qs)
        blk0, blk1 = proj @ blk0, proj @ blk1
        blk0.eliminate_zeros()
        blk1.eliminate_zeros()
        eye = sparse.identity(s, format="csr")
        perm = _group_order(s, sizes)
        M0 = sparse.kron(eye, blk0, format="csr")[perm]
        M1 = sparse.kron(eye, blk1, format="csr")[perm]
        # Gauge row: zero stress at zero strain and velocity, e_q(0, 0) = 0. h + a q is invisible to the
        # dynamics (d/dz of a constant stress vanishes), so without it e_q carries an arbitrary offset.
        n_g = 2 * s * n
        gauge0 = sparse.csr_matrix(([1.0], ([0], [n_g + 1])), shape=(1, n_g + 2))
        M0 = sparse.vstack([sparse.hstack([M0, sparse.csr_matrix((M0.shape[0], 2))]), gauge0], format="csr")
        M1 = sparse.vstack([sparse.hstack([M1, sparse.csr_matrix((M1.shape[0], 2))]),
                            sparse.csr_matrix((1, n_g + 2))], format="csr")
        X = np.stack([d.p[slices].ravel(), d.q[slices].ravel()], axis=1)
        X = np.vstack([X, np.zeros((1, 2))])
        y = np.concatenate([d.q_t[slices, 1:-1] @ Qs[0], d.p_t[slices, 1:-1] @ Qs[1], d.p[slices] @ Qs[2]],
                           axis=1)  # per slice: the coordinates of [q_t; p_t; v]
        y = np.append(y.ravel()[perm], 0.0)
        groups = np.repeat([0, 1, 2, 3], [s * sizes[0], s * sizes[1], s * sizes[2], 1])
        # The body force's direction in the rows: -g on every p_t node, seen in the subspace the p_t data
        # live in (Q_pt^T 1 in coordinates, Q_pt Q_pt^T 1 on the nodes). Why projected on the nodes too:
        # the static sag a uniform force holds has every odd mode, but the modal data keep only the
        # leading ones; the force's part outside them balances the sag's part the reconstruction left
        # out, so on the nodes it is a misfit no stiffness can explain. Unprojected, the fit traded it
        # against T, most where the swing is small next to the sag (the later windows of a recording),
        # where the learned T came out well above what the modes' own frequencies say.
        force_dir = np.zeros(y.size)
        Qf = d.row_bases[1]
        force_dir[groups == 1] = np.tile(Qf.sum(axis=0) if joint else Qf @ Qf.sum(axis=0), s)
        if joint:
            factor = d.data_factor(slices, project=True)
            var = np.zeros(y.size)
        else:
            factor = np.zeros((y.size, 0))
            var = np.concatenate([d.var_q_t[slices, 1:-1].ravel(), d.var_p_t[slices, 1:-1].ravel(),
                                  d.var_p[slices].ravel(), [0.0]])
        # Prior-mean gradients at the data points, interleaved like g: (p, 0) and (0, q), so that the
        # mean gradient is mp + T mq.
        mp = np.stack([X[:, 0], np.zeros(len(X))], axis=1).ravel()
        mq = np.stack([np.zeros(len(X)), X[:, 1]], axis=1).ravel()
        if gauge_var is None:
            # The gauge is a convention, held tightly: its noise is a millionth of the stress scale squared.
            gauge_var = 1e-6 * float(np.var(d.q)) * float(np.var(d.p_t[slices, 1:-1]) + 1e-30)
        return _Design(damping=damping, slices=slices, M0=M0, M1=M1, X=X, y=y, var=var, factor=factor,
                       sigma_data=factor @ factor.T, groups=groups, force_dir=force_dir, mp=mp, mq=mq,
                       prior=prior, gauge_var=gauge_var, jitter=jitter)

    def _initial(self, des: _Design) -> np.ndarray:
        # Length scales a few data spreads wide (h is smooth over the region the data visit); sigma_f2 so
        # that the prior gradient std matches the spread of the data; noise a small share of each
        # equation's spread; tension, damping and body force from the linear string's momentum balance.
        X, y, groups = des.X, des.y, des.groups
        sp, sq = X.std(axis=0) + 1e-12
        lp, lq = 3 * sp, 3 * sq
        noise = [math.log(1e-3 * np.var(y[groups == g]) + 1e-30) for g in range(3)]
        # Least squares of p_t = T D q + c S p - g. Why c too: log c is the parameter, so the evidence's
        # gradient in it is c times that in c, and from a near-zero start the optimiser never moved it (a
        # viscous string was fitted with no damping, and lost the evidence to the structural one).
        rows = groups == 1
        A = np.stack([np.asarray(des.M0 @ des.mq)[rows], np.asarray(des.M1 @ des.mp)[rows], -des.force_dir[rows]],
                     axis=1)
        t0, c0, _ = np.linalg.lstsq(A, y[rows], rcond=None)[0] if np.any(A[:, 0]) else (0.0, 0.0, 0.0)
        log_t = math.log(t0) if t0 > 0 else 0.0
        log_c = math.log(c0) if c0 > 1e-4 else math.log(1e-4)
        return np.array([math.log(4 * (lp * sp) ** 2), math.log(lp), math.log(lq), log_c, *noise, 0.0, log_t])

    def _nll(self, theta: np.ndarray, des: _Design, with_grad: bool = True) -> tuple[float, np.ndarray] | dict:
        """Negative log marginal likelihood and its analytic gradient in ``theta``.

        ``theta = (log sigma_f2, log l_p, log l_q, log c, log n_qt, log n_pt, log n_v, g, log T)``; ``T``
        (the prior-mean tension) is used only with ``des.prior``. With
        ``W = C^-1 - alpha alpha^T`` every kernel derivative is ``0.5 tr(W dC)``, and since
        ``C = M K M^T + Sigma_data + diag(noise)`` (``Sigma_data`` fixed) that is a sum over
        ``G = M^T W M`` times ``dK`` elementwise.
        """
        sf2, lp, lq, c = np.exp(theta[:4])
        noise = np.exp(theta[4:7])
        g = theta[7]
        tension = math.exp(theta[8]) if des.prior else 0.0
        X, groups = des.X, des.groups
        M = des.M0 + c * des.M1
        K, (B, k, r, lr, lam) = _grad_gram(X, sf2, np.array([lp, lq]), parts=True)
        n = X.shape[0]
        MK = np.asarray((M @ K))
        C = np.asarray((M @ MK.T).T)
        C = 0.5 * (C + C.T) + des.sigma_data
        C[np.diag_indices_from(C)] += des.var + np.append(noise, des.gauge_var)[groups] + des.jitter
        m_grad = des.mp + tension * des.mq if des.prior else np.zeros(2 * n)
        resid = des.y + g * des.force_dir - M @ m_grad
        try:
            L = np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            return (1e25, np.zeros_like(theta)) if with_grad else {"ok": False}
        alpha = cho_solve((L, True), resid)
        nll = 0.5 * resid @ alpha + np.log(np.diag(L)).sum() + 0.5 * resid.size * math.log(2 * math.pi)
        if not with_grad:
            return {"ok": True, "nll": float(nll), "C": C, "L": L, "alpha": alpha, "M": M, "K": K,
                    "resid": resid, "tension": tension}
        W = cho_solve((L, True), np.eye(C.shape[0])) - np.outer(alpha, alpha)
        MtW = np.asarray(M.T @ W)
        G = np.asarray((M.T @ MtW.T).T)  # M^T W M
        grad = np.zeros_like(theta)
        grad[0] = 0.5 * np.sum(G * K)
        G4 = G.reshape(n, 2, n, 2)
        for e in range(2):
            re2 = lam[e] * r[..., e] ** 2  # d log k / d log l_e
            total = 0.0
            for cc in range(2):
                for dd in range(2):
                    dB = B[:, cc, :, dd] * re2
                    dl = -2.0 * lam[cc] * k if (cc == dd == e) else 0.0
                    dl = dl + 2.0 * lr[..., cc] * lr[..., dd] * k * ((cc == e) + (dd == e))
                    total += np.sum(G4[:, cc, :, dd] * (dB + dl))
            grad[1 + e] = 0.5 * total
        M1tW = np.asarray(des.M1.T @ W)
        grad[3] = c * np.sum(np.asarray((M.T @ M1tW.T).T) * K)  # c tr(W M1 K M^T), both terms
        diagW = np.diag(W)
        for gi in range(3):  # group 3 (the gauge) has a fixed noise level
            grad[4 + gi] = 0.5 * noise[gi] * diagW[groups == gi].sum()
        grad[7] = alpha @ des.force_dir
        if des.prior:  # the mean enters the residual: d nll = alpha^T d resid
            grad[3] -= c * alpha @ (des.M1 @ m_grad)
            grad[8] = -tension * alpha @ (M @ des.mq)
        return float(nll), grad

    def _fit_structure(self, damping: str, c: float | None = None) -> _StructureFit:
        """Optimise the evidence of ``damping`` (with ``c`` given, the damping is held there)."""
        n_s = self.data_.t.size
        opt_slices = np.unique(np.linspace(0, n_s - 1, min(self.config.n_opt_slices, n_s)).round().astype(int))
        des = self._design(damping, opt_slices, prior=self.config.prior_mean == "linear-string")
        theta0 = self._initial(des)
        if c is not None:
            theta0[3] = math.log(max(c, 1e-8))
        # Jitter relative to the prior data variance at the start (probed without jitter), then held fixed
        # so the gradient is exact.
        probe = self._nll(theta0, des, with_grad=False)
        des = dataclasses.replace(
            des, jitter=self.config.jitter * float(np.mean(np.diag(probe["C"]))) if probe["ok"] else 1e-8)
        lo = theta0 + np.array([-12, -4, -4, -16, -25, -25, -25, -np.inf, -6])
        hi = theta0 + np.array([12, 4, 4, 16, 8, 8, 8, np.inf, 6])
        if not des.prior:
            lo[8] = hi[8] = theta0[8]
        lo[3], hi[3] = (theta0[3], theta0[3]) if c is not None else (math.log(1e-8), math.log(1e3))
        res = minimize(self._nll, theta0, args=(des,), jac=True, method="L-BFGS-B",
                       bounds=list(zip(lo, hi)), options={"maxiter": self.config.max_iter})
        theta = res.x
        full = self._design(damping, np.arange(n_s), prior=des.prior, gauge_var=des.gauge_var, jitter=des.jitter)
        post = self._nll(theta, full, with_grad=False)
        # All slices are more nearly redundant than the optimisation slices, so their Gram matrix may
        # fail to factorise at the jitter the evidence was optimised with: raise it tenfold, at most
        # three times (to 1000 times, still far below the data's noise), before giving up.
        for _ in range(3):
            if post["ok"]:
                break
            full = dataclasses.replace(full, jitter=10 * max(full.jitter, 1e-12))
            post = self._nll(theta, full, with_grad=False)
        if not post["ok"]:
            raise DataError("GP-dPHS posterior is numerically singular; raise `jitter` or use fewer slices.")
        return _StructureFit(design=full, theta=theta, nll=float(res.fun), post=post,
                             status=OptimizerStatus.from_result(res))

    def _set_posterior(self, damping: str, fit: _StructureFit) -> None:
        th = fit.theta
        self.damping_ = damping
        self.c_ = fit.c
        self.sigma_f2_ = float(np.exp(th[0]))
        self.lengthscales_ = (float(np.exp(th[1])), float(np.exp(th[2])))
        self.noise_var_ = tuple(float(v) for v in np.exp(th[4:7]))
        self.force_ = float(-th[7])
        post, des = fit.post, fit.design
        self.prior_tension_ = float(post["tension"])
        self.nll_ = fit.nll
        self.jitter_ = float(des.jitter)
        self.optimizer_success_ = fit.status.success
        self.optimizer_message_ = fit.status.message
        self.optimizer_iterations_ = fit.status.iterations
        self._M = post["M"].toarray()
        self._X = des.X
        self._y = post["resid"]  # data minus body force and prior mean: what the GP residual explains
        self._noise_diag = des.var + np.append(self.noise_var_, des.gauge_var)[des.groups]
        self._data_factor = des.factor
        # What rebuilds the data factor (the model file stores these rather than the factor itself).
        d = self.data_
        if self.config.data_covariance == "joint":
            self._coef_cov, self._basis, self._coef_index = d.coef_cov, d.basis, tuple(d.coef_index)
        else:
            self._coef_cov, self._basis, self._coef_index = np.zeros((0, 0)), np.zeros((3, d.z.size, 0)), (0, 1, 0)
        self._L = post["L"]
        beta = (self._M.T @ post["alpha"]).reshape(-1, 2)
        self.mean_ = SEGradientExpansion(centres=self._X.copy(), weights=beta,
                                         lengthscales=np.array(self.lengthscales_), sigma_f2=self.sigma_f2_,
                                         quadratic=self._quadratic())

    def _quadratic(self) -> np.ndarray:
        """Curvatures ``(a_p, a_q)`` of the prior mean (zero for the zero-mean GP)."""
        return np.array([1.0, self.prior_tension_]) if self.prior_tension_ > 0 else np.zeros(2)

    def _solve(self, b: np.ndarray) -> np.ndarray:
        return cho_solve((self._L, True), b)

    # ------------------------------------------------------------------ posterior
    def _check_fitted(self) -> None:
        if not hasattr(self, "mean_"):
            raise ConfigError("This GPdPHS is not fitted yet; call `fit(field)` first.")

    def h_mean(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posterior mean of the energy density (up to a constant)."""
        self._check_fitted()
        return self.mean_.h(p, q)

    def grad_mean(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient ``(e_p, e_q)`` of the posterior-mean density, in closed form."""
        self._check_fitted()
        return self.mean_.grad(p, q)

    def _k_hg(self, x: np.ndarray) -> np.ndarray:
        """``Cov(h(x_m), g)`` for the stacked gradients g at the data points: (m, 2n)."""
        inv_l2 = 1.0 / np.asarray(self.lengthscales_) ** 2
        r = x[:, None, :] - self._X[None, :, :]
        k = self.sigma_f2_ * np.exp(-0.5 * np.einsum("mnd,d->mn", r * r, inv_l2))
        return (r * inv_l2 * k[..., None]).reshape(x.shape[0], -1)

    def h_cov(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posterior covariance matrix of ``h`` at the points ``(p_m, q_m)`` (flattened)."""
        self._check_fitted()
        x = np.stack([np.ravel(p), np.ravel(q)], axis=1).astype(float)
        inv_l2 = 1.0 / np.asarray(self.lengthscales_) ** 2
        r = x[:, None, :] - x[None, :, :]
        prior = self.sigma_f2_ * np.exp(-0.5 * np.einsum("abd,d->ab", r * r, inv_l2))
        from scipy.linalg import solve_triangular

        V = solve_triangular(self._L, self._M @ self._k_hg(x).T, lower=True)
        return prior - V.T @ V

    def h_var(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posterior variance of ``h`` at each ``(p, q)`` (broadcast)."""
        self._check_fitted()
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        x = np.stack([p.ravel(), q.ravel()], axis=1)
        from scipy.linalg import solve_triangular

        out = np.empty(x.shape[0])
        for a in range(0, x.shape[0], 512):
            V = solve_triangular(self._L, self._M @ self._k_hg(x[a : a + 512]).T, lower=True)
            out[a : a + 512] = self.sigma_f2_ - np.sum(V * V, axis=0)
        return np.clip(out, 0.0, None).reshape(p.shape)

    def _grad_reduction(self, x: np.ndarray) -> np.ndarray:
        """``L^-1 M Cov(g(X), g(x))``: the whitened covariance of the data with the gradients at ``x``, (rows, 2m)."""
        from scipy.linalg import solve_triangular

        K = _grad_cross(x, self._X, self.sigma_f2_, np.asarray(self.lengthscales_))  # (2m, 2n)
        return solve_triangular(self._L, self._M @ K.T, lower=True)

    def grad_cov(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Joint posterior covariance of the gradient ``(e_p, e_q)`` of ``h`` at the points ``(p_m, q_m)``.

        Parameters
        ----------
        p, q : array_like
            Points (broadcast, then flattened).

        Returns
        -------
        ndarray (2m, 2m)
            Interleaved per point: ``e_p`` of point 0, ``e_q`` of point 0, ``e_p`` of point 1, ...

        Notes
        -----
        ``Cov = K_gg(x, x) - K_gg(x, X) M^T C^-1 M K_gg(X, x)`` with ``K_gg`` the gradient-gradient SE kernel.
        The prior mean (the linear string with the learned tension) is a fixed function and adds nothing.
        """
        self._check_fitted()
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        x = np.stack([p.ravel(), q.ravel()], axis=1)
        prior = _grad_cross(x, x, self.sigma_f2_, np.asarray(self.lengthscales_))
        V = self._grad_reduction(x)
        cov = prior - V.T @ V
        return 0.5 * (cov + cov.T)

    def grad_var(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior variances of the gradient ``(e_p, e_q)`` of ``h`` at each ``(p, q)``, in closed form.

        Parameters
        ----------
        p, q : array_like
            Points (broadcast).

        Returns
        -------
        var_p, var_q : ndarray
            Of the broadcast shape of ``p`` and ``q``: the diagonal of :meth:`grad_cov`, the prior
            ``sigma_f2 / l_p^2`` and ``sigma_f2 / l_q^2`` less the reduction by the data.
        """
        self._check_fitted()
        p, q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
        x = np.stack([p.ravel(), q.ravel()], axis=1)
        prior = self.sigma_f2_ / np.asarray(self.lengthscales_) ** 2
        out = np.empty((x.shape[0], 2))
        for a in range(0, x.shape[0], 256):
            V = self._grad_reduction(x[a : a + 256])
            out[a : a + 256] = prior - np.sum(V * V, axis=0).reshape(-1, 2)
        out = np.clip(out, 0.0, None)
        return out[:, 0].reshape(p.shape), out[:, 1].reshape(p.shape)

    def sample(self, n: int, *, seed: int = 0) -> list[SampleDensity]:
        """``n`` deterministic sample densities by pathwise conditioning (seeded).

        Each sample is ``h0 + k_hy C^-1 (y - eps - M grad h0(X))`` with ``h0`` an RFF prior draw and
        ``eps ~ N(0, Sigma_data + diag(noise))`` drawn as ``F xi_1 + sqrt(diag(noise)) xi_2`` with ``F`` the
        factor of the data covariance; every sample is a closed-form function, and their mean converges to the
        posterior mean at the Monte Carlo rate ``1 / sqrt(n)``.
        """
        self._check_fitted()
        if n < 1:
            raise ConfigError(f"`n` must be >= 1; got {n}.")
        rng = np.random.default_rng(seed)
        F = self.config.n_features
        ls = np.asarray(self.lengthscales_)
        out = []
        for _ in range(n):
            prior = RandomFourierFunction(
                omega=rng.standard_normal((F, 2)) / ls, phase=rng.uniform(0, 2 * np.pi, F),
                coef=rng.standard_normal(F), amplitude=math.sqrt(2 * self.sigma_f2_ / F),
            )
            _, g0 = prior.values_and_grads(self._X)
            eps = (self._data_factor @ rng.standard_normal(self._data_factor.shape[1])
                   + rng.standard_normal(self._y.size) * np.sqrt(self._noise_diag))
            w = self._M.T @ self._solve(self._y - eps - self._M @ g0.ravel())
            corr = SEGradientExpansion(centres=self._X.copy(), weights=w.reshape(-1, 2),
                                       lengthscales=ls.copy(), sigma_f2=self.sigma_f2_, quadratic=self._quadratic())
            out.append(SampleDensity(prior=prior, correction=corr))
        return out

    def pde(self, grid: int, density: object | None = None) -> StringPDE:
        """The method-of-lines model driven by the posterior mean (or another ``density``)."""
        self._check_fitted()
        return StringPDE(density if density is not None else self.mean_, grid=grid,
                         length=self.length_, damping=self.damping_, c=self.c_, force=self.force_)
