"""Figures of studies, drawn from task outputs only (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# Colour-blind-safe pair (Okabe & Ito 2008) for the two compared methods.
METHOD_COLOURS = {"lifted": "#0072B2", "icp": "#D55E00"}
METHOD_LABELS = {"lifted": "LM with lifted correspondences (Taylor et al. 2014)",
                 "icp": "ICP alternation (closest points, then LM)"}


def convergence_figure(curves: dict[str, list[dict[str, Any]]], path: str | Path) -> Path:
    """Energy against LM iteration and against wall-clock time, one line per run.

    Args:
        curves: method -> list of {"run": name, "history": [{"iteration", "energy", "time_s"}, ...]}.
        path: PNG to write.
    """
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for method, runs in sorted(curves.items()):
        colour = METHOD_COLOURS.get(method)
        for k, run in enumerate(runs):
            h = run["history"]
            if not h:
                continue
            e = [x["energy"] for x in h]
            it = list(range(1, len(e) + 1))
            t = [x.get("time_s", float("nan")) for x in h]
            label = METHOD_LABELS.get(method, method) if k == 0 else None
            axes[0].plot(it, e, color=colour, label=label, lw=1.5, alpha=0.9)
            axes[1].plot(t, e, color=colour, label=label, lw=1.5, alpha=0.9)
    axes[0].set_xlabel("LM iteration")
    axes[1].set_xlabel("wall-clock time (s)")
    for ax in axes:
        ax.set_ylabel("total energy (supplement weights, cm units)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle("Convergence of the correspondence fit: lifted LM against the ICP baseline")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def calibration_figure(coverage: dict[str, Any], path: str | Path) -> Path:
    """Empirical coverage of the true quantities against the nominal level of the
    central interval, for the MCMC posterior and the Laplace approximation.

    Args:
        coverage: tag ("mcmc", "laplace", "calibrated") -> {"curve": {"levels", "coverage"}, "n"}.
        path: PNG to write.
    """
    path = Path(path)
    fig, ax = plt.subplots(figsize=(5, 5), constrained_layout=True)
    ax.plot([0, 1], [0, 1], color="0.5", lw=1, ls="--", label="perfect calibration")
    colours = {"mcmc": "#0072B2", "laplace": "#D55E00", "calibrated": "#009E73"}
    labels = {"mcmc": "MCMC (emcee)", "laplace": "Laplace (Gauss-Newton at the MAP)",
              "calibrated": "calibrated (MCMC + learnt discrepancy)"}
    for tag, c in sorted(coverage.items()):
        cur = c.get("curve", {})
        if cur.get("coverage"):
            ax.plot(cur["levels"], cur["coverage"], "o-", color=colours.get(tag), ms=4,
                    label=f"{labels.get(tag, tag)} (n = {c.get('n', 0)})")
    ax.set_xlabel("nominal level of the central interval")
    ax.set_ylabel("fraction of true values inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Calibration of the shape posterior (digit and palm lengths)", fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
