"""Split conformal prediction for out-of-distribution monitoring and for calibrated uncertainty bands.

The package is independent of any particular forecaster: it works with any object that satisfies
:class:`WindowPredictor` (``n_history`` frames in, ``n_horizon`` frames out, plus its own ``prepare``
step that turns a :class:`~piml_casadi.DeflectionField` into an array in the predictor's working units).

Per-window test
---------------
The nonconformity score of a window is ``R = max_j RMS_j``, the largest over the ``n_horizon`` forecast
steps of the root-mean-square error over the points of that step (``reduce="mean"`` averages the steps
instead). With ``K`` calibration scores from windows that were not used for training and are
exchangeable with the test window (one window per held-out trajectory, at a seeded uniformly random
offset), the threshold is the ``k``-th smallest calibration score with ``k = ceil((K + 1)(1 - delta))``;
when ``k > K`` the threshold is ``+inf`` (nothing can be flagged) and a :class:`ConformalWarning` says how
many calibration windows are needed. A window is flagged when ``R > threshold``, which is the same event
as the conformal p-value ``(1 + #{R_i >= R}) / (K + 1)`` being ``<= delta``. For a test window
exchangeable with the calibration windows, ``P(flag) <= delta`` (and ``>= delta - 1/(K + 1)`` without
ties).

Persistent decision (the model switch)
--------------------------------------
Windows of one stream overlap and their scores are strongly correlated, so per-window exceedances come in
clusters: a "run of ``m`` flags" at the per-window level alone would fire on most long in-distribution
streams. The monitor therefore calibrates the *stream* as well. For a stream with window scores
``R_1, R_2, ...`` define the run statistic ``Q_H = max_{t <= H} min(R_{t-m+1}, ..., R_t)`` (the highest
level exceeded by ``m`` consecutive windows within the first ``H`` checks). Over the ``K_s`` held-out
calibration trajectories (each monitored from its start over ``H`` checks) the switch threshold ``C_s`` is
the conformal threshold of the ``Q`` values at level ``switch_delta``. The stream is declared OOD, and
stays OOD (latched), at the first check where the last ``m`` window scores all exceed
``max(threshold, C_s)``, i.e. a run of ``m`` per-window flags that also clears the stream-calibrated level.
A window that cannot be scored (masked history frames, or no valid observed entry) gets a NaN score and
p-value, is never flagged, and breaks a run.
Because the declaration within ``H`` checks implies ``Q_H > C_s``, an in-distribution stream exchangeable
with the calibration trajectories switches within its first ``H`` checks with probability at most
``switch_delta`` (exact, finite-sample; beyond ``H`` checks the bound is not claimed). One chance
exceedance never switches the model.

Bands for the physics branch
----------------------------
:func:`calibrate_band` uses the same rule on the scores ``max |s - mu| / sigma`` of exchangeable
calibration samples and returns the multiplier ``kappa`` such that ``|s - mu| <= kappa * sigma`` holds at
every point of a new exchangeable sample with probability at least ``1 - delta``.

Online calibration of a forecast band
-------------------------------------
In flight the forecasts are neither exchangeable with the calibration forecasts nor with each other, and
an offline ``kappa`` need not hold. :class:`AdaptiveConformal` adapts one threshold from the scores as
they arrive: adaptive conformal inference (``rule="aci"``, Gibbs and Candes 2021) moves the conformal
level, quantile tracking (``rule="quantile"``, Angelopoulos, Candes and Tibshirani 2023) the threshold
itself. Both guarantee, for every score sequence, a long-run miss rate within ``O(1/(gamma T))`` of the
target ``alpha`` (ACI: ``(max(alpha, 1 - alpha) + gamma) / (gamma T)``), and nothing about one step.
:class:`HorizonConformal` keeps one rule per lead time ``tau = 1..H`` of a forecast (Dixit et al. 2023),
records the forecasts and scores each against the truth ``tau`` steps later, judged against the band it was
flown with; :func:`choose_level` picks the per-lead level whose bands miss at most ``delta`` of the
calibration forecasts anywhere in the horizon (an empirical statement on the calibration set).
"""

from ._band import BandCalibration as BandCalibration, calibrate_band as calibrate_band
from ._calibration import ConformalCalibration as ConformalCalibration
from ._monitor import (
    ConformalMonitor as ConformalMonitor,
    MonitorConfig as MonitorConfig,
    MonitorResult as MonitorResult,
)
from ._adaptive import AdaptiveConformal as AdaptiveConformal
from ._online import (
    ForecastConformal as ForecastConformal,
    ForecastOutcome as ForecastOutcome,
    HorizonConformal as HorizonConformal,
    HorizonStep as HorizonStep,
    LevelChoice as LevelChoice,
    choose_level as choose_level,
    horizon_scores as horizon_scores,
)
from ._predictor import WindowPredictor as WindowPredictor
from ._rules import (
    ConformalWarning as ConformalWarning,
    conformal_pvalues as conformal_pvalues,
    conformal_rank as conformal_rank,
    conformal_threshold as conformal_threshold,
)
from ._scores import (
    calibration_scores as calibration_scores,
    sliding_windows as sliding_windows,
    window_scores as window_scores,
)
from ._stream import MonitorStep as MonitorStep, MonitorStream as MonitorStream
from ._switch import SwitchCalibration as SwitchCalibration, run_statistic as run_statistic

__all__ = [
    "ConformalWarning",
    "WindowPredictor",
    "conformal_rank",
    "conformal_threshold",
    "conformal_pvalues",
    "window_scores",
    "run_statistic",
    "ConformalCalibration",
    "SwitchCalibration",
    "BandCalibration",
    "calibrate_band",
    "MonitorConfig",
    "MonitorStep",
    "MonitorResult",
    "MonitorStream",
    "ConformalMonitor",
    "sliding_windows",
    "calibration_scores",
    "AdaptiveConformal",
    "HorizonConformal",
    "ForecastConformal",
    "HorizonStep",
    "ForecastOutcome",
    "LevelChoice",
    "horizon_scores",
    "choose_level",
]
