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


#: How the calibration figures name and colour each kind of interval (Okabe & Ito 2008).
INTERVAL_LABELS = {"mcmc": "MCMC (emcee)", "laplace": "Laplace", "calibrated": "calibrated (ahs sample's default)",
                   "conformal": "split conformal"}
INTERVAL_COLOURS = {"mcmc": "#0072B2", "laplace": "#D55E00", "calibrated": "#009E73", "conformal": "#CC79A7"}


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
    labels = {"mcmc": "MCMC (emcee)", "laplace": "Laplace (Gauss-Newton at the MAP)",
              "calibrated": "calibrated (MCMC + learnt discrepancy)"}
    for tag, c in sorted(coverage.items()):
        cur = c.get("curve", {})
        if cur.get("coverage"):
            ax.plot(cur["levels"], cur["coverage"], "o-", color=INTERVAL_COLOURS.get(tag), ms=4,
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


def held_out_calibration_figure(evaluation: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """Calibration curves and PIT histograms of held-out cases.

    Top row, one panel per part (bones, derived lengths): the coverage of each
    method's central Gaussian interval against its nominal level (``curve``), with the
    Clopper-Pearson 95 % interval of the 50 % and 90 % coverage as error bars (the
    intervals' own quantiles, or the conformal ones, at those two levels).  Bottom row,
    for the bones: the PIT histogram of each Gaussian method (flat when calibrated,
    U-shaped when over-confident, a hump when too wide).

    Args:
        evaluation: :func:`ahs.infer.calibration.evaluate`'s output
            ({"bones": {method: {"0.5", "0.9", "curve", "pit_hist"}, "n", "fits"}, "quantities": ...}).
        path: PNG to write.
        title: what the fits were (added to the figure's title).
    """
    path = Path(path)
    parts = [p for p in ("bones", "quantities") if p in evaluation]
    bones = evaluation.get("bones", {})
    pits = [m for m in INTERVAL_LABELS if "pit_hist" in bones.get(m, {})]
    ncol = max(len(parts), len(pits), 1)
    fig, axes = plt.subplots(2, ncol, figsize=(4.2 * ncol, 8), constrained_layout=True, squeeze=False)
    titles = {"bones": "every bone length", "quantities": "digit and palm lengths"}
    for k, part in enumerate(parts):
        ax, ev = axes[0, k], evaluation[part]
        ax.plot([0, 1], [0, 1], color="0.5", lw=1, ls="--", label="perfect calibration")
        for m, label in INTERVAL_LABELS.items():
            row = ev.get(m)
            if not row:
                continue
            c = INTERVAL_COLOURS[m]
            if "curve" in row:
                ax.plot(row["curve"]["levels"], row["curve"]["coverage"], "-", color=c, lw=1.2, alpha=0.8)
            for lv in ("0.5", "0.9"):
                cv = row.get(lv, {}).get("coverage")
                if cv and cv.get("n"):
                    ax.errorbar([float(lv)], [cv["rate"]], yerr=[[cv["rate"] - cv["ci95"][0]], [cv["ci95"][1] - cv["rate"]]],
                                fmt="o", color=c, ms=5, capsize=3, label=label if lv == "0.5" else None)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("nominal level of the central interval")
        ax.set_ylabel("share of held-out true values inside")
        ax.set_title(f"{titles[part]} ({ev.get('n', 0)} cases, {ev.get('fits', 0)} fits)", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=7)
    for k in range(len(parts), ncol):
        axes[0, k].axis("off")
    for k, m in enumerate(pits):
        ax, h = axes[1, k], bones[m]["pit_hist"]
        n = max(sum(h), 1)
        ax.bar([0.05 + 0.1 * i for i in range(len(h))], [10 * v / n for v in h], width=0.1,
               color=INTERVAL_COLOURS[m], edgecolor="white")
        ax.axhline(1.0, color="0.3", lw=1, ls="--")
        ax.set_xlim(0, 1)
        ax.set_xlabel("PIT of the true bone length")
        ax.set_ylabel("density")
        ax.set_title(f"PIT: {INTERVAL_LABELS[m]}", fontsize=10)
    for k in range(len(pits), ncol):
        axes[1, k].axis("off")
    fig.suptitle("Calibration of the shape posterior on held-out subjects" + (f": {title}" if title else ""))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
