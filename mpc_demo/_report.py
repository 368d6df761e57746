"""What the closed loop measured: the JSON summary, further details, the bands' coverage in flight and the
plug-and-play planner's switch, from the :class:`~mpc_demo._closed_loop.EpisodeResult` of each episode."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from piml_casadi import DataError

from ._closed_loop import EpisodeResult

__all__ = ["summarise", "details", "band_coverage", "switch_summary"]


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summarise(results: Sequence[EpisodeResult], names: Sequence[str] | None = None) -> dict:
    """The documented JSON summary: ``{"episodes", "planners": {NAME: {...}}}``.

    Per planner: ``collisions`` (episodes with a collision), ``min_clearance_m`` (smallest over all
    episodes), ``time_to_goal_s`` (median over the episodes that reached the goal; None if none did),
    ``solve_ms_median``, ``solve_ms_p95`` and ``solve_ms_max`` (over all solver runs), ``step_ms_median``,
    ``step_ms_p95`` and ``step_ms_max`` (over all control steps: forecast with its state estimate, band
    and solve or fallback), ``failed_solves`` (total failed steps, those shown infeasible before solving
    included). At the top level, ``solver``: the planner's back end, and ``forecast_build_s_median``: the
    median seconds of the GP-dPHS forecast's C build per episode (None when it was not compiled,
    :attr:`ClosedLoopConfig.compile_forecast`). ``gp-dphs`` also has ``band``: ``delta``,
    ``forecasts``, ``forecast_miss_rate``, ``entry_miss_rate``, ``kappa_median``, ``longest_miss_run`` and
    ``rolling_coverage_min`` of :func:`band_coverage` and ``kappa_offline_median`` (the episodes'
    split-conformal kappas before the flights); None if no finite forecast was flown.
    """
    if not results:
        raise DataError("No episode results to summarise.")
    names = list(names or results[0].runs)
    out: dict = {"episodes": len(results), "solver": results[0].solver,
                 "forecast_build_s_median": _median_or_none([r.forecast_build_s for r in results]), "planners": {}}
    for name in names:
        runs = [r.runs[name] for r in results]
        ms = np.concatenate([r.solve_ms for r in runs])
        step = np.concatenate([r.step_ms for r in runs])
        ttg = np.array([r.time_to_goal for r in runs if r.reached])
        out["planners"][name] = {
            "collisions": int(sum(r.collided for r in runs)),
            "min_clearance_m": float(min(r.min_clearance for r in runs)),
            "time_to_goal_s": _finite_or_none(float(np.median(ttg))) if ttg.size else None,
            "solve_ms_median": float(np.median(ms)) if ms.size else None,
            "solve_ms_p95": float(np.percentile(ms, 95)) if ms.size else None,
            "solve_ms_max": float(np.max(ms)) if ms.size else None,
            "step_ms_median": float(np.median(step)) if step.size else None,
            "step_ms_p95": float(np.percentile(step, 95)) if step.size else None,
            "step_ms_max": float(np.max(step)) if step.size else None,
            "failed_solves": int(sum(r.failed for r in runs)),
        }
        if name in ("gp-dphs", "pnp"):
            out["planners"][name]["band"] = _band_summary(results, name)
        if name == "pnp":
            out["planners"][name].update(switch_summary(results))
    return out


def _median_or_none(values: Sequence[float | None]) -> float | None:
    vals = [float(v) for v in values if v is not None and math.isfinite(v)]
    return float(np.median(vals)) if vals else None


def switch_summary(results: Sequence[EpisodeResult]) -> dict:
    """The ``pnp`` planner's switch over the episodes: ``switched`` (episodes in which the monitor declared
    OOD), ``switch_frame_median`` (frames from the start of monitoring to the declaration),
    ``switch_latency_s_median`` (declaration to a planner-ready GP-dPHS, waits for frames and wall-clock
    compute included), ``fit_s_median`` and ``calibration_s_median`` (wall clock of each part),
    ``not_ready`` (switched episodes without a planner-ready model) and ``held_s_median`` (time the robot
    held a safe state after its start, over the switched episodes)."""
    sw = [r.switch for r in results if r.switch is not None and r.switch.switched]
    held = [r.runs["pnp"].held * r.dt for r in results if r.switch is not None and r.switch.switched and "pnp" in r.runs]
    return {
        "switched": len(sw),
        "switch_frame_median": _median_or_none([s.switch_frame for s in sw]),
        "switch_latency_s_median": _median_or_none([s.latency_s for s in sw]),
        "fit_s_median": _median_or_none([s.fit_seconds for s in sw]),
        "calibration_s_median": _median_or_none([s.calibration_seconds for s in sw]),
        "not_ready": sum(s.t_ready is None for s in sw),
        "held_s_median": _median_or_none(held),
    }


def _band_summary(results: Sequence[EpisodeResult], name: str = "gp-dphs") -> dict | None:
    try:
        band = band_coverage(results, name)
    except DataError:  # no finite forecast was flown: nothing to report
        return None
    keys = ("forecasts", "forecast_miss_rate", "entry_miss_rate", "kappa_median", "longest_miss_run",
            "rolling_coverage_min")
    offline = [r.kappa for r in results if r.kappa is not None] if name == "gp-dphs" else \
        [r.switch.kappa for r in results if r.switch is not None and r.switch.kappa is not None]
    return {"delta": float(results[0].delta), **{k: band[k] for k in keys},
            "kappa_offline_median": float(np.median(offline)) if offline else None}


def band_coverage(results: Sequence[EpisodeResult], name: str = "gp-dphs", *, window: int = 50) -> dict:
    """How often the true motion left a planner's band in its forecaster's forecasts, as flown.

    Each forecast flown (one per control step, every horizon step and planner node) is checked against the
    episode's truth with the per-lead multipliers it was flown with (:meth:`PlannerRun.kappa_at`). A
    forecast is missed if the truth leaves its band ``mean +- kappa_tau std`` at any entry: the event the
    level ``delta`` bounds.

    Returns
    -------
    dict
        ``forecasts``, ``missed``, ``forecast_miss_rate``, ``entry_miss_rate`` (single entries outside),
        ``kappa_median`` (over the flown forecasts and lead times; infinite bands count as infinite),
        ``longest_miss_run`` (most consecutive missed forecasts in one flight), ``rolling_coverage_min``
        (the lowest coverage over ``window`` consecutive forecasts of one flight, None if no flight is that
        long), ``max_score`` (the largest ``|truth - mean| / std``), and per episode the misses in flight
        order (``per_episode_misses``, for plots).

    Raises
    ------
    DataError
        If no result flew ``name`` or it made no forecast.
    """
    n_fc = n_miss = n_entries = n_entry_miss = 0
    max_score, longest, rolling_min = 0.0, 0, math.inf
    flown_kappas, per_episode = [], []
    for r in results:
        run = r.runs.get(name)
        if run is None:
            continue
        misses = []
        for k, (mean, std) in sorted(r.forecasts.get(name, {}).items()):
            if k >= len(run.plans) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
                continue  # not flown (the robot had arrived), or diverged
            kappa = run.kappa_at(k, mean.shape[1])
            times = r.forecast_times(k, mean.shape[1])
            err = np.abs(r.episode.truth.at(times, r.z_nodes).T - mean)
            with np.errstate(invalid="ignore"):  # inf * 0 at the fixed ends: an infinite band holds
                out = err > np.nan_to_num(kappa[None, :] * std, nan=np.inf)
            n_fc += 1
            misses.append(bool(out.any()))
            n_entries += out.size
            n_entry_miss += int(out.sum())
            flown_kappas.append(kappa)
            with np.errstate(divide="ignore", invalid="ignore"):
                max_score = max(max_score, float(np.nanmax(np.where(std > 0, err / std, np.inf))))
        per_episode.append(misses)
        n_miss += sum(misses)
        run_len = 0
        for m in misses:
            run_len = run_len + 1 if m else 0
            longest = max(longest, run_len)
        if len(misses) >= window:
            rolling = 1.0 - np.convolve(np.array(misses, dtype=float), np.ones(window) / window, mode="valid")
            rolling_min = min(rolling_min, float(rolling.min()))
    if n_fc == 0:
        raise DataError(f"No finite `{name}` forecast was flown; nothing to check the band on.")
    return {"forecasts": n_fc, "missed": n_miss, "forecast_miss_rate": n_miss / n_fc,
            "entry_miss_rate": n_entry_miss / n_entries, "kappa_median": float(np.median(np.concatenate(flown_kappas))),
            "longest_miss_run": longest, "rolling_coverage_min": None if math.isinf(rolling_min) else rolling_min,
            "max_score": max_score, "per_episode_misses": per_episode}


def details(results: Sequence[EpisodeResult], names: Sequence[str] | None = None) -> dict:
    """Further figures: per planner reached count, median path length, fallbacks, IPOPT solves, failed
    steps shown infeasible before solving (``infeasible_unsolved``, part of the failed solves), steps
    held (``held``) and, per episode (``"per_episode"``), time to goal (None if not reached), minimum
    clearance, solves, failed solves and those shown infeasible;
    for ``gp-dphs`` and ``pnp`` the band's coverage of the true motion during the flights
    (:func:`band_coverage`); per episode kappa, the number of calibration forecasts, the monitor's OOD
    decision on the observation window and (``"switch"``) the ``pnp`` planner's :class:`SwitchRecord` as
    a dict."""
    names = list(names or results[0].runs)
    out = {}
    for name in names:
        runs = [r.runs[name] for r in results]
        out[name] = {
            "reached": int(sum(r.reached for r in runs)),
            "path_length_m_median": float(np.median([r.path_length for r in runs])),
            "fallback_shifted": int(sum(r.fallbacks["shifted"] for r in runs)),
            "fallback_retreat": int(sum(r.fallbacks["retreat"] for r in runs)),
            "solves": int(sum(r.solve_ms.size for r in runs)),
            "infeasible_unsolved": int(sum(r.infeasible for r in runs)),
            "held": int(sum(r.held for r in runs)),
            # per episode, in the order of ``results``: which flights are late, fail or come close
            "per_episode": {
                "time_to_goal_s": [_finite_or_none(r.time_to_goal) for r in runs],
                "min_clearance_m": [float(r.min_clearance) for r in runs],
                "solves": [int(r.solve_ms.size) for r in runs],
                "failed_solves": [int(r.failed) for r in runs],
                "infeasible_unsolved": [int(r.infeasible) for r in runs],
            },
        }
    for name in ("gp-dphs", "pnp"):
        if name in names:
            try:
                out[name]["band"] = band_coverage(results, name)
            except DataError:  # no finite forecast was flown: nothing to report
                out[name]["band"] = None
    out["kappa"] = [r.kappa for r in results]
    out["switch"] = [None if r.switch is None else dataclasses.asdict(r.switch) for r in results]
    out["ood_declared"] = [r.ood for r in results]
    out["n_calibration"] = [r.n_calibration for r in results]
    return out
