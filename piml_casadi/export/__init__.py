"""CasADi export of a fitted GP-dPHS.

``export_functions(model, horizon=, dt=, grid=, samples=, seed=)`` builds the functions
``hamiltonian``, ``hamiltonian_var``, ``energy``, ``rhs``, ``step``, ``rollout``, ``forecast``,
``deflection_at``, ``deflection_stage`` and ``estimate`` (the moving-horizon state estimate from raw frames);
``write_export`` saves them as ``DIR/NAME.casadi`` with a JSON manifest, an acados-style model and a do-mpc
template that build on them (and, with ``codegen=True`` or a :class:`CodegenConfig`, C sources and a
shared library ``libPREFIX.so`` whose symbols are ``PREFIX_NAME``, optionally with derivatives for NLP
solvers); ``compile_function`` compiles one function (a forecaster's ``forecast``) to C and loads it into
the running process. ``check_export_target`` says, before any work, whether a directory may receive an export: a new
or empty one, or an earlier export and nothing else. A missed tolerance of the Chebyshev samples warns
with :class:`ApproximationWarning`.
"""

from ._config import (
    FUNCTION_NAMES as FUNCTION_NAMES,
    MANIFEST_SCHEMA as MANIFEST_SCHEMA,
    MANIFEST_VERSION as MANIFEST_VERSION,
    ExportConfig as ExportConfig,
    ExportedModel as ExportedModel,
)
from ._approximation import ApproximationWarning as ApproximationWarning
from ._codegen import (
    C_EXCLUDED_BY_DEFAULT as C_EXCLUDED_BY_DEFAULT,
    DEFAULT_CFLAGS as DEFAULT_CFLAGS,
    NATIVE_CFLAGS as NATIVE_CFLAGS,
    CodegenConfig as CodegenConfig,
    compile_function as compile_function,
)
from ._functions import export_functions as export_functions, forecast_function as forecast_function
from ._manifest import model_hash as model_hash
from ._write import check_export_target as check_export_target, write_export as write_export
from ._symbolic import ChebyshevDensity as ChebyshevDensity, fit_chebyshev as fit_chebyshev
from ._symbolic import ChebyshevSplineDensity as ChebyshevSplineDensity, fit_chebyshev_spline as fit_chebyshev_spline

__all__ = [
    "C_EXCLUDED_BY_DEFAULT",
    "DEFAULT_CFLAGS",
    "NATIVE_CFLAGS",
    "FUNCTION_NAMES",
    "MANIFEST_SCHEMA",
    "MANIFEST_VERSION",
    "ApproximationWarning",
    "ChebyshevDensity",
    "ChebyshevSplineDensity",
    "CodegenConfig",
    "ExportConfig",
    "ExportedModel",
    "check_export_target",
    "compile_function",
    "export_functions",
    "forecast_function",
    "fit_chebyshev",
    "fit_chebyshev_spline",
    "model_hash",
    "write_export",
]
