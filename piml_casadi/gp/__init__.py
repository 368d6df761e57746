"""Gaussian processes of the package: the field GP on s(t, z) and the GP-dPHS on the energy density."""

from ._dphs import (
    DerivativeData as DerivativeData,
    GPdPHS as GPdPHS,
    GPdPHSConfig as GPdPHSConfig,
    load_model as load_model,
    save_model as save_model,
)
from ._expansion import (
    RandomFourierFunction as RandomFourierFunction,
    SampleDensity as SampleDensity,
    SEGradientExpansion as SEGradientExpansion,
)
from ._field_gp import FieldGP as FieldGP, FieldGPConfig as FieldGPConfig

__all__ = [
    "DerivativeData",
    "FieldGP",
    "FieldGPConfig",
    "GPdPHS",
    "GPdPHSConfig",
    "RandomFourierFunction",
    "SEGradientExpansion",
    "SampleDensity",
    "load_model",
    "save_model",
]
