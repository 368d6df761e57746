"""What the hyperparameter optimiser reported, and the warning when it did not converge.

Both GPs of the package maximise their evidence with scipy's L-BFGS-B. Its result says whether it
converged; a fit that ignores it hands back the last iterate as if it were the optimum. The fits keep
the status as attributes and warn with :class:`~piml_casadi.gp.ConvergenceWarning` otherwise.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

from scipy.optimize import OptimizeResult

from .._errors import ConvergenceWarning

__all__ = ["OptimizerStatus", "warn_if_not_converged"]

# L-BFGS-B's status 1: the iteration limit `maxiter` or the evaluation limit `maxfun` was reached.
_LIMIT_REACHED = 1


@dataclass(frozen=True, kw_only=True)
class OptimizerStatus:
    """The end of one L-BFGS-B run.

    Attributes
    ----------
    success : bool
        Whether the optimiser reports convergence.
    message : str
        The optimiser's reason for stopping.
    iterations : int
        L-BFGS iterations run.
    limit_reached : bool
        Whether it stopped at its iteration (or evaluation) limit, rather than for another reason.
    """

    success: bool
    message: str
    iterations: int
    limit_reached: bool

    @classmethod
    def from_result(cls, res: OptimizeResult) -> OptimizerStatus:
        """The status of a :func:`scipy.optimize.minimize` result (L-BFGS-B)."""
        message = res.message.decode() if isinstance(res.message, bytes) else str(res.message)
        return cls(success=bool(res.success), message=message, iterations=int(res.nit),
                   limit_reached=int(res.status) == _LIMIT_REACHED)


def warn_if_not_converged(status: OptimizerStatus, fit: str, option: str, max_iter: int, *,
                          stacklevel: int) -> None:
    """Issue a :class:`ConvergenceWarning` naming ``fit`` unless ``status`` reports convergence.

    Parameters
    ----------
    status : OptimizerStatus
        The optimiser's status.
    fit : str
        Which fit it was, as the message names it (``"the field GP's hyperparameter fit"``).
    option : str
        The option that sets the iteration limit, named in the advice.
    max_iter : int
        Its value in this fit.
    stacklevel : int
        Passed to :func:`warnings.warn`, counted from this function (1 is the caller).
    """
    if status.success:
        return
    if status.limit_reached:
        # A deliberately small max_iter (for speed) lands here too: the result is then still not the
        # optimum, and saying so is the point; the advice is the one thing that helps.
        advice = f"raise `{option}` (now {max_iter}) until this warning goes away"
    else:
        # A line search that cannot make progress is not cured by more iterations: the objective is
        # flat or inaccurate at the precision asked for; the last iterate is often usable.
        advice = ("more iterations do not help here; check that the fitted hyperparameters are plausible, "
                  "and if they are not, the data (scaling, masked or repeated frames)")
    warnings.warn(ConvergenceWarning(
        f"{fit} did not converge in {status.iterations} L-BFGS iterations ({status.message}); the model uses "
        f"the last iterate, which may fall short of the evidence optimum: {advice}."
    ), stacklevel=stacklevel + 1)
