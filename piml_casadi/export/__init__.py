"""CasADi export of a fitted GP-dPHS (issue 8; DESIGN.md section 6).

``export_functions(model, horizon=, dt=, grid=, samples=, seed=)`` builds the functions
``hamiltonian``, ``hamiltonian_var``, ``energy``, ``rhs``, ``step``, ``rollout``, ``forecast`` and
``deflection_at``; ``write_export`` saves them as ``DIR/NAME.casadi`` with a JSON manifest (and, with
``codegen=True``, C sources and a shared library).
"""

from ._export import (
    FUNCTION_NAMES as FUNCTION_NAMES,
    ExportConfig as ExportConfig,
    ExportedModel as ExportedModel,
    export_functions as export_functions,
    model_hash as model_hash,
    write_export as write_export,
)
from ._symbolic import ChebyshevDensity as ChebyshevDensity, fit_chebyshev as fit_chebyshev

__all__ = [
    "FUNCTION_NAMES",
    "ChebyshevDensity",
    "ExportConfig",
    "ExportedModel",
    "export_functions",
    "fit_chebyshev",
    "model_hash",
    "write_export",
]
