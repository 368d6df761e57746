"""Forecasts of a deflection field with uncertainty: one engine, one interface.

- **Interface** (:class:`Forecaster`): ``forecast(history, times) -> Forecast``, ``mean`` and ``std`` of
  shape ``(len(times), n_positions)``. The GP-dPHS forecaster, the baselines and the nominal LSTM have it.
- **State estimates**: the field GP's posterior (:func:`estimate_state`) or a moving-horizon estimate with
  the model, linearised about its equilibrium (:class:`MovingHorizonEstimator`), built once per model and
  a millisecond per estimate. Both are causal: nothing after the forecast start is read.
- **Ensembles**: the posterior-mean density and pathwise sample Hamiltonians (:meth:`GPdPHS.sample`) of a
  fitted model; the forecast mean is the posterior-mean model's trajectory and the std the samples'
  spread (:func:`ensemble_statistics`, the one definition). :class:`GPdPHSForecaster` integrates them with
  fixed-step RK4 (:func:`rk4_step`), in numpy or through the exported CasADi ``forecast`` function, and
  says which in :attr:`Forecast.backend`; :func:`forecast_model` integrates each member with the adaptive
  solver, for evaluations.
- **Model error**: the std also carries the error that grows with lead time (a white force on the string,
  :func:`fit_process_noise`, learned from the model's own residuals on its training frames), and the
  state estimate uses the camera's noise as the field GP found it (:class:`ObservationNoise`).
- **Calibration**: :func:`calibrate_kappa` scales a forecaster's band by split conformal prediction on
  frames observed before the forecasts are used; :func:`calibrate_online` starts per-lead multipliers
  there and adapts them in flight from the errors of earlier forecasts
  (:class:`~piml_casadi.conformal.HorizonConformal`).
"""

from ._calibrate import (
    calibrate_kappa as calibrate_kappa,
    calibrate_online as calibrate_online,
    calibration_forecasts as calibration_forecasts,
    online_band as online_band,
)
from ._discrepancy import ProcessNoise as ProcessNoise, fit_process_noise as fit_process_noise
from ._config import ForecastConfig as ForecastConfig
from ._ensemble import (
    EnsembleGrad as EnsembleGrad,
    ensemble_statistics as ensemble_statistics,
    ensemble_variance as ensemble_variance,
    rk4_ensemble as rk4_ensemble,
    rk4_step as rk4_step,
)
from ._estimate import (
    MovingHorizonEstimator as MovingHorizonEstimator,
    ObservationNoise as ObservationNoise,
    equilibrium_and_jacobian as equilibrium_and_jacobian,
    estimate_state as estimate_state,
    estimate_state_mhe as estimate_state_mhe,
    fundamental_mode as fundamental_mode,
)
from ._gpdphs import (
    BACKENDS as BACKENDS,
    GPdPHSForecastConfig as GPdPHSForecastConfig,
    GPdPHSForecaster as GPdPHSForecaster,
)
from ._physics import forecast_density as forecast_density, forecast_model as forecast_model
from ._protocol import Forecaster as Forecaster, at_positions as at_positions
from ._result import Forecast as Forecast, StateEstimate as StateEstimate

__all__ = [
    "BACKENDS",
    "EnsembleGrad",
    "Forecast",
    "ForecastConfig",
    "Forecaster",
    "GPdPHSForecastConfig",
    "GPdPHSForecaster",
    "MovingHorizonEstimator",
    "ObservationNoise",
    "ProcessNoise",
    "StateEstimate",
    "at_positions",
    "calibrate_kappa",
    "calibrate_online",
    "calibration_forecasts",
    "ensemble_statistics",
    "ensemble_variance",
    "equilibrium_and_jacobian",
    "estimate_state",
    "estimate_state_mhe",
    "fit_process_noise",
    "fundamental_mode",
    "online_band",
    "forecast_density",
    "forecast_model",
    "rk4_ensemble",
    "rk4_step",
]
