"""Figures of one episode (separate from the computation): a PNG and an animation.

The PNG has four panels: the robot's y over time (when each planner crosses the obstacle's plane, and the
``pnp`` planner's declaration, hold and switch to GP-dPHS), the true deflection where the robot crosses
with the band at the step before the crossing, a front view (x-z) of the obstacle snapshots with the band
and the robot where it crosses the plane, and the band's multipliers in flight. The band shown is
GP-dPHS's (else the ``pnp`` planner's). The animation shows the front and side views at the control rate.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402

from piml_casadi import DataError  # noqa: E402
from piml_casadi.files import atomic_path  # noqa: E402
from piml_casadi.plots import save_figure  # noqa: E402

from ._closed_loop import EpisodeResult  # noqa: E402
from ._report import band_coverage  # noqa: E402
from ._scenario import ScenarioConfig, obstacle_world_points  # noqa: E402

__all__ = ["plot_episode", "animate_episode", "animation_suffix"]

_COLOURS = {"oracle": "k", "pnp": "tab:green", "gp-dphs": "tab:blue", "gp-dphs-mean": "tab:cyan",
            "nominal-lstm": "tab:orange", "hold-last": "tab:red"}


def _banded(result: EpisodeResult) -> str | None:
    """The planner whose band the figure shows: gp-dphs, else pnp, else none."""
    return next((n for n in ("gp-dphs", "pnp") if n in result.runs and result.forecasts.get(n)), None)


def _front(scenario: ScenarioConfig, z: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World x and z of obstacle points (the front view)."""
    w = obstacle_world_points(scenario, z, s)
    return w[..., 0], w[..., 2]


def _crossing_step(run) -> int:
    """Index of the control step at which the robot is closest to the obstacle's plane (y = 0)."""
    return int(np.argmin(np.abs(run.states[:, 1])))


def _plot_band(ax, result: EpisodeResult) -> None:
    """The band in flight: multipliers over the flight and the forecasts the truth left."""
    name = _banded(result)
    if name is None:
        ax.set_axis_off()
        return
    run = result.runs[name]
    try:
        band = band_coverage([result], name)
    except DataError:
        ax.set_axis_off()
        return
    n = band["forecasts"]
    h = next(iter(result.forecasts[name].values()))[0].shape[1]
    steps = np.array(sorted(k for k, (m, sd) in result.forecasts[name].items()
                            if k < len(run.plans) and np.all(np.isfinite(m)) and np.all(np.isfinite(sd))))
    t = steps * result.dt
    kap = np.array([run.kappa_at(int(k), h) for k in steps])
    if np.all(kap == kap[:, :1]):  # one multiplier for the whole horizon
        ax.plot(t, kap[:, 0], label="kappa flown (every lead)")
    else:
        for lead in sorted({1, (h + 1) // 2, h}):
            ax.plot(t, kap[:, lead - 1], label=f"kappa flown, lead {lead}")
    if name == "gp-dphs":
        ax.axhline(run.kappa, color="0.5", ls="--", lw=1, label=f"offline kappa {run.kappa:.2f}")
    missed = np.array(band["per_episode_misses"][0], dtype=bool)
    ax.plot(t[missed], np.zeros(missed.sum()), "x", color="tab:red", label="truth left the band")
    rolling = band["rolling_coverage_min"]
    ax.set(xlabel="time since start [s]", ylabel="band multiplier",
           title=f"{name} band in flight: truth outside in {band['forecast_miss_rate']:.0%} of {n} forecasts\n"
                 f"(delta {result.delta:g}), longest run {band['longest_miss_run']}"
                 + ("" if rolling is None else f", lowest 50-forecast coverage {rolling:.0%}"))
    ax.title.set_fontsize(9)
    ax.legend(fontsize=7)


def plot_episode(result: EpisodeResult, scenario: ScenarioConfig, path: str | os.PathLike[str]) -> Path:
    """Write a PNG of one episode (robot paths, the switch, obstacle snapshots with the band) atomically."""
    ep = result.episode
    truth = ep.truth
    fig, axes = plt.subplots(1, 4, figsize=(21, 4.8))
    ax_y, ax_t, ax_f, ax_b = axes
    for name, run in result.runs.items():
        c = _COLOURS.get(name, None)
        label = f"{name}{' (collision)' if run.collided else ''}"
        ax_y.plot(run.times - ep.t_start, run.states[:, 1], color=c, label=label)
    r = scenario.robot.radius
    ax_y.axhspan(-r, r, color="0.85", label="plane +- r")
    sw = result.switch
    if sw is not None and sw.switched:
        ax_y.axvline(sw.t_declared - ep.t_start, color="tab:red", lw=1, label="pnp: OOD declared")
        if sw.t_ready is not None:
            ax_y.axvline(sw.t_ready - ep.t_start, color="tab:green", lw=1, ls="--", label="pnp: GP-dPHS ready")
            if sw.t_ready > ep.t_start:
                ax_y.axvspan(max(0.0, sw.t_declared - ep.t_start), sw.t_ready - ep.t_start, color="tab:green",
                             alpha=0.1, label="pnp holds")
    ax_y.set(xlabel="time since start [s]", ylabel="robot y [m]", title="Crossing the obstacle's plane")
    ax_y.legend(fontsize=8)

    # Deflection where the robot crosses, over time, and each robot's height while near the plane.
    banded = _banded(result)
    ref = result.runs.get(banded) if banded else next(iter(result.runs.values()))
    z_r = float(np.clip(np.median((ref.states[:, :3] - scenario.end0) @ scenario.chord_dir), 0.0, scenario.length))
    t_fine = np.linspace(ep.t_start, ep.t_start + max(run.times[-1] - ep.t_start for run in result.runs.values()), 400)
    ax_t.plot(t_fine - ep.t_start, truth.at(t_fine, [z_r])[:, 0], color="0.3", lw=2,
              label="true deflection where the robot crosses")
    fc = result.forecasts.get(banded, {}) if banded else {}
    if fc:
        k = max(0, _crossing_step(ref) - 1)
        if k in fc:
            mean, std = fc[k]
            j = int(np.argmin(np.abs(result.z_nodes - z_r)))
            th = result.forecast_times(k, mean.shape[1])
            kap = ref.kappa_at(k, mean.shape[1])
            ax_t.fill_between(th - ep.t_start, mean[j] - kap * std[j], mean[j] + kap * std[j], color="tab:blue",
                              alpha=0.3, label=f"{banded} band (kappa {kap.min():.2f})" if kap.min() == kap.max()
                              else f"{banded} band (kappa {kap.min():.2f} to {kap.max():.2f})")
            ax_t.plot(th - ep.t_start, mean[j], color="tab:blue", lw=1)
    for name, run in result.runs.items():
        near = np.abs(run.states[:, 1]) < r + 0.02
        height = (run.states[near, :3] - scenario.end0) @ scenario.up
        ax_t.plot(run.times[near] - ep.t_start, height, ".", ms=4, color=_COLOURS.get(name),
                  label=f"{name} near the plane")
    ax_t.set(xlabel="time since start [s]", ylabel="deflection direction [m]",
             title=f"At {z_r:.3f} m along the obstacle")
    ax_t.legend(fontsize=7)

    # Front view at the gp-dphs crossing.
    k = _crossing_step(ref)
    t_c = ref.times[k]
    zt = truth.field.z
    for dt_snap, alpha in ((-0.04, 0.25), (-0.02, 0.5), (0.0, 1.0)):
        s = truth.at([t_c + dt_snap])[0]
        ax_f.plot(*_front(scenario, zt, s), color="0.2", alpha=alpha, lw=2 if dt_snap == 0 else 1,
                  label="true obstacle" if dt_snap == 0 else None)
    if fc and max(0, k - 1) in fc:
        mean, std = fc[max(0, k - 1)]
        kap = ref.kappa_at(max(0, k - 1), mean.shape[1])[0]
        lo_x, lo_z = _front(scenario, result.z_nodes, mean[:, 0] - kap * std[:, 0])
        hi_x, hi_z = _front(scenario, result.z_nodes, mean[:, 0] + kap * std[:, 0])
        ax_f.fill(np.r_[lo_x, hi_x[::-1]], np.r_[lo_z, hi_z[::-1]], color="tab:blue", alpha=0.3,
                  label=f"{banded} mean +- kappa std")
    for name, run in result.runs.items():
        kk = _crossing_step(run)
        ax_f.add_patch(plt.Circle((run.states[kk, 0], run.states[kk, 2]), r, fill=False, color=_COLOURS.get(name)))
    lo, hi = scenario.box_lower, scenario.box_upper
    ax_f.add_patch(plt.Rectangle((lo[0], lo[2]), hi[0] - lo[0], hi[2] - lo[2], fill=False, ls="--", color="0.5"))
    ax_f.set(xlabel="x [m]", ylabel="z [m]", title="Front view at the crossing", aspect="equal")
    ax_f.legend(fontsize=7, loc="lower left")
    _plot_band(ax_b, result)
    fig.suptitle(ep.label)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=110)
    return path


def animation_suffix() -> str:
    """The extension :func:`animate_episode` writes: ``.gif`` with Pillow, else ``.mp4`` with OpenCV."""
    try:
        import PIL  # noqa: F401
    except ImportError:
        return ".mp4"
    return ".gif"


def animate_episode(result: EpisodeResult, scenario: ScenarioConfig, path: str | os.PathLike[str], *,
                    every: int = 2, fps: int = 25) -> Path:
    """Write an animation (gif with pillow, else mp4 with OpenCV) of one episode; returns the path written.

    The suffix of ``path`` is replaced by ``.gif`` or ``.mp4`` according to the writer available.
    """
    ep = result.episode
    runs = result.runs
    n = max(run.times.size for run in runs.values())
    dt = next(iter(runs.values())).times[1] - next(iter(runs.values())).times[0]
    frames = list(range(0, n, every))
    fig, (ax_f, ax_s) = plt.subplots(1, 2, figsize=(10, 4))
    zt = ep.truth.field.z
    r = scenario.robot.radius
    (line,) = ax_f.plot([], [], color="0.2", lw=2)
    (side,) = ax_s.plot([], [], color="0.2", lw=4)
    circles_f, circles_s = {}, {}
    for name in runs:
        circles_f[name] = plt.Circle((0, 0), r, fill=False, color=_COLOURS.get(name), label=name)
        circles_s[name] = plt.Circle((0, 0), r, fill=False, color=_COLOURS.get(name))
        ax_f.add_patch(circles_f[name])
        ax_s.add_patch(circles_s[name])
    lo, hi = scenario.box_lower, scenario.box_upper
    rest_x, rest_z = _front(scenario, zt, np.zeros_like(zt))
    ax_f.set(xlim=(min(rest_x.min(), lo[0]) - 0.1, max(rest_x.max(), hi[0]) + 0.1),
             ylim=(min(rest_z.min(), lo[2]) - 0.12, max(rest_z.max(), hi[2]) + 0.12), aspect="equal",
             xlabel="x [m]", ylabel="z [m]", title="front view")
    ax_s.set(xlim=(lo[1], hi[1]), ylim=ax_f.get_ylim(), aspect="equal", xlabel="y [m]", ylabel="z [m]",
             title="side view")
    ax_f.legend(fontsize=7, loc="lower left")
    title = fig.suptitle("")

    def draw(i: int):
        t = ep.t_start + i * dt
        s = ep.truth.at([t])[0]
        fx, fz = _front(scenario, zt, s)
        line.set_data(fx, fz)
        side.set_data([0.0, 0.0], [fz.min(), fz.max()])
        for name, run in runs.items():
            k = min(i, run.times.size - 1)
            circles_f[name].center = (run.states[k, 0], run.states[k, 2])
            circles_s[name].center = (run.states[k, 1], run.states[k, 2])
        title.set_text(f"{ep.label}   t = {t - ep.t_start:.2f} s")
        return [line, side, title, *circles_f.values(), *circles_s.values()]

    path = Path(path)
    target = path.with_suffix(animation_suffix())
    if target.suffix == ".gif":
        anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False)
        with atomic_path(target, suffix=".gif") as tmp:
            anim.save(tmp, writer=animation.PillowWriter(fps=fps))
    else:
        import cv2

        with atomic_path(target, suffix=".mp4") as tmp:
            writer = None
            for i in frames:
                draw(i)
                fig.canvas.draw()
                img = np.asarray(fig.canvas.buffer_rgba())[..., :3]
                if writer is None:
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (img.shape[1], img.shape[0]))
                writer.write(img[..., ::-1].copy())
            if writer is not None:
                writer.release()
    plt.close(fig)
    return target
