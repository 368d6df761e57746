"""Ground-truth simulators: the nonlinear damped string and the paper's pendulum-stick data set D0.

Both are seeded and deterministic for a given seed, and return :class:`~piml_casadi.DeflectionField`
objects like the recordings.
"""

from __future__ import annotations

from ._stick import (
    StickConfig as StickConfig,
    simulate_stick as simulate_stick,
    stick_angles as stick_angles,
    stick_dataset as stick_dataset,
)
from ._string import (
    DEFAULT_HALF_LIFE as DEFAULT_HALF_LIFE,
    DEFAULT_LENGTH as DEFAULT_LENGTH,
    DEFAULT_TENSION as DEFAULT_TENSION,
    StringConfig as StringConfig,
    StringDensity as StringDensity,
    StringSimulation as StringSimulation,
    default_damping as default_damping,
    pluck_shape as pluck_shape,
    simulate_string as simulate_string,
)

__all__ = [
    "DEFAULT_HALF_LIFE",
    "DEFAULT_LENGTH",
    "DEFAULT_TENSION",
    "StickConfig",
    "StringConfig",
    "StringDensity",
    "StringSimulation",
    "default_damping",
    "pluck_shape",
    "simulate_stick",
    "simulate_string",
    "stick_angles",
    "stick_dataset",
]
