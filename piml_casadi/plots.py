"""Figures (matplotlib, Agg backend), kept apart from the computations they show."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._io import atomic_path
from .field import DeflectionField

__all__ = ["plot_evaluation", "save_figure"]


def save_figure(fig, path: str | os.PathLike[str], *, dpi: int = 120) -> Path:  # noqa: ANN001 - a Figure
    """Save ``fig`` as PNG atomically (temporary file, then rename) and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)


def plot_evaluation(result, path: str | os.PathLike[str], *, n_points: int = 3) -> Path:  # noqa: ANN001
    """Observed vs forecast deflection at a few points (with 2-sigma bands) and NMSE over the test span."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train: DeflectionField = result.train
    test: DeflectionField = result.test
    idx = np.linspace(1, test.n_points - 2, n_points).round().astype(int)
    fig, axes = plt.subplots(n_points + 1, 1, figsize=(9, 2.4 * (n_points + 1)), sharex=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    var = float(np.var(test.s[test.mask]))
    for ax, j in zip(axes[:-1], idx):
        ax.plot(train.t, 1e3 * train.s[:, j], ".", color="0.6", ms=3, label="observed (train)")
        ax.plot(test.t, 1e3 * test.s[:, j], ".", color="k", ms=3, label="observed (test)")
        for c, (name, r) in zip(colors, result.methods.items()):
            fc = r.forecast
            ax.plot(fc.t, 1e3 * fc.mean[:, j], color=c, label=name)
            sd = fc.predictive_std
            if sd is not None:
                ax.fill_between(fc.t, 1e3 * (fc.mean[:, j] - 2 * sd[:, j]), 1e3 * (fc.mean[:, j] + 2 * sd[:, j]),
                                color=c, alpha=0.2)
        ax.set_ylabel(f"s(z={test.z[j]:.3f} m) [mm]")
        ax.set_xlim(train.t[max(0, train.n_frames - 60)], test.t[-1])
    axes[0].legend(fontsize=7, ncol=3, loc="upper left")
    ax = axes[-1]
    for c, (name, r) in zip(colors, result.methods.items()):
        rows = test.mask.any(axis=1)  # frames with at least one valid observation (repeated frames are masked)
        err = np.where(test.mask, (r.forecast.mean - test.s) ** 2, 0.0)[rows].sum(axis=1) / test.mask[rows].sum(axis=1)
        ax.plot(test.t[rows], err / var, color=c, label=f"{name} (NMSE {r.nmse:.4f})")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("squared error / var")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)
