"""Options of GP-dPHS (:class:`GPdPHSConfig`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .._errors import ConfigError
from ..pde import DAMPING_STRUCTURES
from ._field_gp import FieldGPConfig

__all__ = ["GPdPHSConfig"]

DampingChoice = Literal["auto", "viscous", "structural"]
PriorMean = Literal["linear-string", "zero"]
DataCovariance = Literal["joint", "independent"]
Dissipation = Literal["trajectory", "evidence"]
TrajectoryPrior = Literal["none", "start", "held"]
TrajectoryFieldGP = Literal["fit", "reuse"]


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
    trajectory_grid : int
        Method-of-lines nodes of the trajectory fit's linear string (:func:`~piml_casadi.gp.fit_linear_string`
        ``grid``); its cost grows with the cube (an eigendecomposition per residual).
    trajectory_prior : {"none", "start", "held"}
        What the evidence takes from the linear string fitted to the trajectories (only with
        ``dissipation="trajectory"``, which fits it anyway): its tension (the prior mean's ``T``) and its
        body force. ``"none"``: nothing, they start from the least squares of the momentum balance on the
        derivative data (:func:`~piml_casadi.gp._design.initial_theta`). ``"start"``: the optimiser starts
        at them, within the same bounds. ``"held"``: they are held there, as ``c`` is, and the evidence
        learns the other hyperparameters (the GP models the departure from that linear string). Why:
        on few slices (8 for the evidence) the evidence can have optima at a much lower ``T`` (a string
        that swings too slowly) or at a body force several times the one the swing's centre shows, which
        the trajectories rule out, since they see the period and the sag directly.
    trajectory_field_gp : {"fit", "reuse"}
        The field GP of the trajectory fit's initial state (:func:`~piml_casadi.gp.fit_linear_string`):
        ``"fit"`` learns its hyperparameters on the first frames; ``"reuse"`` takes those of the model's
        field GP (learned on all the training frames) and only conditions, which saves one
        hyperparameter fit.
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
    trajectory_grid: int = 31
    trajectory_prior: TrajectoryPrior = "none"
    trajectory_field_gp: TrajectoryFieldGP = "fit"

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
        if not isinstance(self.field_gp, FieldGPConfig):
            raise ConfigError(f"`field_gp` must be a FieldGPConfig; got {type(self.field_gp).__name__}.")
        if self.trajectory_prior not in ("none", "start", "held"):
            raise ConfigError(f"`trajectory_prior` must be 'none', 'start' or 'held'; got {self.trajectory_prior!r}.")
        if self.trajectory_prior != "none" and self.dissipation != "trajectory":
            raise ConfigError(f"`trajectory_prior={self.trajectory_prior!r}` needs `dissipation='trajectory'` (the "
                              "trajectory fit supplies the tension and force); use `trajectory_prior='none'` with the "
                              "evidence's damping.")
        if self.trajectory_prior != "none" and self.prior_mean != "linear-string":
            raise ConfigError(f"`trajectory_prior={self.trajectory_prior!r}` needs `prior_mean='linear-string'` (the "
                              "tension is the prior mean's).")
        if not (isinstance(self.trajectory_grid, int) and self.trajectory_grid >= 5):
            raise ConfigError(f"`trajectory_grid` must be an integer >= 5; got {self.trajectory_grid!r}.")
        if self.trajectory_field_gp not in ("fit", "reuse"):
            raise ConfigError(f"`trajectory_field_gp` must be 'fit' or 'reuse'; got {self.trajectory_field_gp!r}.")
        if not (0 <= self.jitter < 1e-2):
            raise ConfigError(f"`jitter` must be in [0, 1e-2); got {self.jitter}.")
