"""piml_casadi: learn GP-dPHS models of flexible obstacles and export them to CasADi.

The public API is what this module exports; the submodules' other names are internal.
"""

from __future__ import annotations

from ._errors import (
    ConfigError as ConfigError,
    DataError as DataError,
    FieldError as FieldError,
    FieldFileError as FieldFileError,
    ModelFileError as ModelFileError,
    PimlError as PimlError,
    RecordingError as RecordingError,
)
from .conformal import ConformalMonitor as ConformalMonitor, MonitorConfig as MonitorConfig, calibrate_band as calibrate_band
from .export import ExportConfig as ExportConfig, export_functions as export_functions, write_export as write_export
from .evaluate import EvaluationResult as EvaluationResult, evaluate as evaluate
from .field import DeflectionField as DeflectionField, nmse as nmse
from .forecast import Forecast as Forecast, ForecastConfig as ForecastConfig, forecast_model as forecast_model
from .gp import (
    FieldGP as FieldGP,
    FieldGPConfig as FieldGPConfig,
    GPdPHS as GPdPHS,
    GPdPHSConfig as GPdPHSConfig,
    load_model as load_model,
    save_model as save_model,
)
from .pde import StringPDE as StringPDE
from .pnp import PlugAndPlay as PlugAndPlay, PnPConfig as PnPConfig, PnPResult as PnPResult, run_pnp as run_pnp
from .recordings import (
    TrackedPoints as TrackedPoints,
    import_points as import_points,
    read_points as read_points,
    shared_data_dir as shared_data_dir,
)
from .sim import (
    StickConfig as StickConfig,
    StringConfig as StringConfig,
    StringDensity as StringDensity,
    simulate_stick as simulate_stick,
    simulate_string as simulate_string,
    stick_dataset as stick_dataset,
)
from .vision import (
    ExtractConfig as ExtractConfig,
    RenderConfig as RenderConfig,
    extract_video as extract_video,
    render_video as render_video,
)

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "calibrate_band",
    "ConfigError",
    "ConformalMonitor",
    "DataError",
    "DeflectionField",
    "evaluate",
    "EvaluationResult",
    "export_functions",
    "ExportConfig",
    "extract_video",
    "ExtractConfig",
    "FieldError",
    "FieldFileError",
    "FieldGP",
    "FieldGPConfig",
    "Forecast",
    "forecast_model",
    "ForecastConfig",
    "GPdPHS",
    "GPdPHSConfig",
    "import_points",
    "load_model",
    "ModelFileError",
    "MonitorConfig",
    "nmse",
    "PimlError",
    "PlugAndPlay",
    "PnPConfig",
    "PnPResult",
    "read_points",
    "RecordingError",
    "render_video",
    "run_pnp",
    "RenderConfig",
    "save_model",
    "shared_data_dir",
    "simulate_stick",
    "simulate_string",
    "stick_dataset",
    "StickConfig",
    "StringConfig",
    "StringDensity",
    "StringPDE",
    "TrackedPoints",
    "write_export",
]
