"""Gaussian processes of the package: the field GP on s(t, z) and the GP-dPHS on the energy density (with
the trajectory fit of the linear string it takes its damping from)."""

from .._errors import ConvergenceWarning as ConvergenceWarning
from ._data import DerivativeData as DerivativeData
from ._dphs import GPdPHS as GPdPHS
from ._dphs_config import GPdPHSConfig as GPdPHSConfig
from ._expansion import (
    RandomFourierFunction as RandomFourierFunction,
    SampleDensity as SampleDensity,
    SEGradientExpansion as SEGradientExpansion,
    rff_grads as rff_grads,
    rff_terms as rff_terms,
    se_expansion_moments as se_expansion_moments,
    se_expansion_terms as se_expansion_terms,
    se_moment_weights as se_moment_weights,
)
from ._field_gp import FieldGP as FieldGP, FieldGPConfig as FieldGPConfig
from ._string_fit import StringFit as StringFit, fit_linear_string as fit_linear_string
from ._model_file import (
    MODEL_SCHEMA as MODEL_SCHEMA,
    MODEL_VERSION as MODEL_VERSION,
    load_model as load_model,
    save_model as save_model,
)

__all__ = [
    "ConvergenceWarning",
    "DerivativeData",
    "FieldGP",
    "FieldGPConfig",
    "GPdPHS",
    "GPdPHSConfig",
    "MODEL_SCHEMA",
    "MODEL_VERSION",
    "RandomFourierFunction",
    "SEGradientExpansion",
    "SampleDensity",
    "StringFit",
    "fit_linear_string",
    "rff_grads",
    "rff_terms",
    "se_expansion_moments",
    "se_expansion_terms",
    "se_moment_weights",
    "load_model",
    "save_model",
]
