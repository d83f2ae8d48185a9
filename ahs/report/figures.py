"""Report figures as PNG bytes (matplotlib, Agg canvas), plus the small statistics
they show.

Every function builds its own :class:`matplotlib.figure.Figure` on an Agg canvas
instead of going through ``pyplot``: no global figure state, no backend switch for
the rest of the process, safe in worker threads.  PNGs are written without the
"Software" metadata so that the same data give byte-identical files (reports can be
diffed).

Conventions: every axis is labelled with its unit, and wherever colour encodes a
value there is a colour bar with the unit.  Categorical colours are the Okabe-Ito
palette (Okabe & Ito 2008, "Color Universal Design"), distinguishable with the
common colour-vision deficiencies, always paired with distinct markers so that
grey-scale prints still separate the methods.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

__all__ = [
    "OKABE_ITO", "MARKERS", "DIVERGING_L_END", "DIVERGING_L_MID",
    "diverging_colormap", "srgb_to_lab", "residual_stats", "depth_comparison_figure",
    "sequential_colours",
    "convergence_figure", "accuracy_figure", "bar_figure",
]

#: Okabe-Ito colour-blind-safe palette (black last: it is used for references).
OKABE_ITO = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9",
             "#F0E442", "#000000")
#: One marker per palette entry, so methods differ in shape as well as colour.
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")

#: CIE L* of both ends of the diverging map (blue and red are equally dark).
DIVERGING_L_END = 40.0
#: CIE L* of the near-white middle (not 100, so zero stays visible on white paper).
DIVERGING_L_MID = 97.0
#: CIE LCh(ab) chroma and hue angles (degrees) of the two ends.  The hues are those
#: of the ends of Moreland's "cool to warm" map (IEEE VIS 2009) and the chroma the
#: largest equal value whose whole straight Lab path to the middle stays inside
#: the sRGB gamut (checked numerically: blue allows about 100, red about 75 at L* 40).
_DIVERGING_CHROMA = 65.0
_HUE_BLUE_DEG = 297.0
_HUE_RED_DEG = 30.0

_DPI = 110
#: Greys for "no data" pixels: light in depth maps, mid grey in the residual map so
#: that it cannot be mistaken for the near-white zero of the diverging map.
_NO_DEPTH_GREY = "0.82"
_NO_OVERLAP_GREY = "0.55"


# ---------------------------------------------------------------------------------
# Colour


def _colour() -> Any:
    """colour-science, imported on first use (it takes about a second)."""
    import colour

    return colour


def _lab_to_srgb(lab: npt.ArrayLike) -> np.ndarray:
    """CIE L*a*b* (D65, L* in 0..100) -> display-encoded sRGB in [0, 1] (clipped).

    The conversion goes Lab -> XYZ (D65) -> linear sRGB -> sRGB transfer function
    (``apply_cctf_encoding=True``): the values are what a PNG or a screen expects.
    """
    colour = _colour()
    lab = np.asarray(lab, dtype=np.float64)
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    xyz = colour.Lab_to_XYZ(lab, illuminant=d65)
    rgb = colour.XYZ_to_sRGB(xyz, illuminant=d65, apply_cctf_encoding=True)
    return np.clip(rgb, 0.0, 1.0)


def srgb_to_lab(rgb: npt.ArrayLike) -> np.ndarray:
    """Display-encoded sRGB in [0, 1], shape (..., 3) -> CIE L*a*b* (D65), same shape.

    The inverse of the map's construction (sRGB decoding, sRGB -> XYZ -> Lab); used
    to check colours, e.g. the lightness profile of a colour map.
    """
    colour = _colour()
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    xyz = colour.sRGB_to_XYZ(np.asarray(rgb, dtype=np.float64), illuminant=d65,
                             apply_cctf_decoding=True)
    return np.asarray(colour.XYZ_to_Lab(xyz, illuminant=d65))


def diverging_colormap(n: int = 256) -> ListedColormap:
    """A blue - near-white - red diverging colour map designed in CIE L*a*b*.

    Why not a stock map: a residual map must make +d and -d equally conspicuous, so
    the map has to be perceptually symmetric about zero.  The ends have the same
    lightness (L* = :data:`DIVERGING_L_END`) and chroma, the middle is the lightest
    entry (L* = :data:`DIVERGING_L_MID`, neutral), and entries are straight-line
    interpolations in Lab, so lightness falls linearly -- in perceptual units -- with
    |value| on both sides.  The Lab colours are converted to sRGB with colour-science
    *including the sRGB transfer function* (gamma encoding), i.e. the stored values
    are display-encoded as matplotlib and PNG viewers assume; interpolating or
    storing linear RGB instead would make the map look too light and asymmetric.

    Args:
        n: number of entries (>= 3).  Entry k stands for t = -1 + 2 k / (n - 1);
            t = -1 is blue (negative), t = +1 red (positive).
    Returns:
        a ListedColormap named "ahs_diverging" with (n, 3) sRGB colours in [0, 1];
        its "bad" colour (masked values) is a mid grey.
    """
    if int(n) != n or n < 3:
        raise ValueError(f"a diverging map needs n >= 3 entries, got {n!r}")
    n = int(n)

    def end(hue_deg: float) -> np.ndarray:
        h = math.radians(hue_deg)
        return np.array([DIVERGING_L_END, _DIVERGING_CHROMA * math.cos(h),
                         _DIVERGING_CHROMA * math.sin(h)])

    blue, red, mid = end(_HUE_BLUE_DEG), end(_HUE_RED_DEG), np.array([DIVERGING_L_MID, 0.0, 0.0])
    t = np.linspace(-1.0, 1.0, n)[:, None]
    # |t| is the distance from the middle; both halves share the same L*(|t|).
    lab = np.where(t < 0, mid + (-t) * (blue - mid), mid + t * (red - mid))
    return ListedColormap(_lab_to_srgb(lab), name="ahs_diverging").with_extremes(
        bad=_NO_OVERLAP_GREY)


# ---------------------------------------------------------------------------------
# Helpers


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Figure, dpi: int = _DPI) -> bytes:
    """The figure as PNG bytes (no Software/date metadata: reproducible bytes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def _depth_image(a: npt.ArrayLike, name: str) -> np.ndarray:
    """(H, W) float64 depth in mm with invalid entries (non-finite, <= 0) set to 0."""
    d = np.array(a, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"{name} must be a non-empty (H, W) depth map, got shape {d.shape}")
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


# ---------------------------------------------------------------------------------
# Depth residuals


def residual_stats(observed_mm: npt.ArrayLike, rendered_mm: npt.ArrayLike) -> dict[str, float]:
    """Agreement of a rendered (model) depth map with an observed one.

    Args:
        observed_mm, rendered_mm: (H, W) depth in millimetres; 0 (or NaN, or
            negative) means no measurement / no model hit.
    Returns:
        dict with
        ``n_overlap`` -- pixels where both are > 0;
        ``n_observed`` / ``n_rendered`` -- pixels with a measurement / a model hit;
        ``median_abs_mm`` -- median |rendered - observed| over the overlap (NaN if
        there is none);
        ``mean_residual_mm`` -- mean signed rendered - observed over the overlap
        (positive: the model lies behind the data; NaN if no overlap);
        ``frac_rendered_only`` -- fraction of the model's pixels with no
        measurement (model outside the observed hand; 0 if the model hits nothing);
        ``frac_observed_only`` -- fraction of the measured pixels with no model hit
        (data the model leaves unexplained; 0 if nothing was measured).
    """
    obs = _depth_image(observed_mm, "observed_mm")
    ren = _depth_image(rendered_mm, "rendered_mm")
    if obs.shape != ren.shape:
        raise ValueError(f"observed {obs.shape} and rendered {ren.shape} depth differ in shape")
    o, r = obs > 0, ren > 0
    both = o & r
    n_overlap, n_obs, n_ren = int(both.sum()), int(o.sum()), int(r.sum())
    res = ren[both] - obs[both]
    return {
        "n_overlap": n_overlap,
        "n_observed": n_obs,
        "n_rendered": n_ren,
        "median_abs_mm": float(np.median(np.abs(res))) if n_overlap else math.nan,
        "mean_residual_mm": float(res.mean()) if n_overlap else math.nan,
        "frac_rendered_only": float((n_ren - n_overlap) / n_ren) if n_ren else 0.0,
        "frac_observed_only": float((n_obs - n_overlap) / n_obs) if n_obs else 0.0,
    }


def depth_comparison_figure(observed_mm: npt.ArrayLike, rendered_mm: npt.ArrayLike,
                            residual_limit_mm: float = 10.0,
                            title: str = "Observed and rendered depth",
                            stem: str | None = None,
                            depth_range_mm: tuple[float, float] | None = None,
                            crop_margin_px: int | None = 24) -> bytes:
    """Three panels for one frame: observed depth, rendered depth, residual.

    Args:
        observed_mm, rendered_mm: (H, W) depth in millimetres, 0 = no measurement /
            no model hit (NaN and negative values count as 0).
        residual_limit_mm: the residual colour scale spans +/- this (mm); larger
            residuals saturate (the colour bar's triangles).
        title: figure title.
        stem: the frame's name (e.g. the file stem "frame_0012"), appended to the
            title when given.
        depth_range_mm: (near, far) limits of the shared depth colour scale; default
            the 1st-99th percentile of all valid depths of both maps, so a few
            outliers do not wash out the hand.
        crop_margin_px: show only the box around every pixel with depth in either map,
            grown by this margin (a hand fills a few percent of a frame); the axes keep
            the frame's pixel coordinates.  None: the whole frame.
    Returns:
        PNG bytes.  The depth panels share a viridis scale; the residual
        (rendered - observed, mm) is shown only where both maps are > 0, with the
        symmetric :func:`diverging_colormap`; everywhere else is grey.
    """
    obs = _depth_image(observed_mm, "observed_mm")
    ren = _depth_image(rendered_mm, "rendered_mm")
    if obs.shape != ren.shape:
        raise ValueError(f"observed {obs.shape} and rendered {ren.shape} depth differ in shape")
    if not (residual_limit_mm > 0 and math.isfinite(residual_limit_mm)):
        raise ValueError(f"residual_limit_mm must be a positive number, got {residual_limit_mm!r}")
    r0 = c0 = 0
    if crop_margin_px is not None:
        rows, cols = np.nonzero((obs > 0) | (ren > 0))
        if rows.size:
            m = int(crop_margin_px)
            r0, r1 = max(0, rows.min() - m), min(obs.shape[0], rows.max() + m + 1)
            c0, c1 = max(0, cols.min() - m), min(obs.shape[1], cols.max() + m + 1)
            obs, ren = obs[r0:r1, c0:c1], ren[r0:r1, c0:c1]
    h, w = obs.shape
    valid = np.concatenate([obs[obs > 0], ren[ren > 0]])
    if depth_range_mm is not None:
        lo, hi = (float(v) for v in depth_range_mm)
    elif valid.size:
        lo, hi = (float(v) for v in np.percentile(valid, [1.0, 99.0]))
    else:
        lo, hi = 0.0, 1.0
    if not hi > lo:
        lo, hi = lo - 1.0, hi + 1.0  # a flat map still needs a non-empty scale

    stats = residual_stats(obs, ren)
    both = (obs > 0) & (ren > 0)
    residual = np.ma.masked_array(ren - obs, mask=~both)

    import matplotlib as mpl

    depth_cmap = mpl.colormaps["viridis"].with_extremes(bad=_NO_DEPTH_GREY)
    res_cmap = diverging_colormap()

    panel_w = 3.7
    panel_h = max(1.6, panel_w * h / w)
    fig = _new_figure(3 * panel_w + 1.6, panel_h + 1.3)
    axes = fig.subplots(1, 3, sharex=True, sharey=True)
    # Pixel (i, j) is centred at (j, i) (ahs.imaging.camera), also in a crop.
    kw = dict(origin="upper", interpolation="nearest", aspect="equal",
              extent=(c0 - 0.5, c0 + w - 0.5, r0 + h - 0.5, r0 - 0.5))
    im0 = axes[0].imshow(np.ma.masked_less_equal(obs, 0), cmap=depth_cmap, vmin=lo, vmax=hi, **kw)
    axes[1].imshow(np.ma.masked_less_equal(ren, 0), cmap=depth_cmap, vmin=lo, vmax=hi, **kw)
    im2 = axes[2].imshow(residual, cmap=res_cmap, vmin=-residual_limit_mm,
                         vmax=residual_limit_mm, **kw)
    axes[0].set_title("observed depth", fontsize=10)
    axes[1].set_title("rendered (model) depth", fontsize=10)
    med = stats["median_abs_mm"]
    med_txt = "no overlapping pixels" if math.isnan(med) else \
        f"median |residual| {med:.2f} mm over {stats['n_overlap']} px"
    axes[2].set_title(f"residual\n({med_txt})", fontsize=10)
    for ax in axes[:2]:
        ax.set_title(ax.get_title() + "\n", fontsize=10)  # align with the 2-line title
    for ax in axes:
        ax.set_xlabel("column (px)")
    axes[0].set_ylabel("row (px)")
    cb0 = fig.colorbar(im0, ax=axes[:2].tolist(), shrink=0.9, pad=0.02, extend="both")
    cb0.set_label("depth (mm)")
    cb2 = fig.colorbar(im2, ax=axes[2], shrink=0.9, pad=0.02, extend="both")
    cb2.set_label("rendered \u2212 observed depth (mm)")
    fig.legend(handles=[Patch(color=_NO_DEPTH_GREY, label="no measurement / no model hit"),
                        Patch(color=_NO_OVERLAP_GREY, label="residual undefined (not both)")],
               loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    fig.suptitle(title if stem is None else f"{title} \u2014 {stem}", fontsize=11)
    return _png(fig)


def sequential_colours(values: npt.ArrayLike, cmap: str = "viridis",
                       limits: tuple[float, float] | None = None
                       ) -> tuple[np.ndarray, float, float]:
    """Per-item sRGB colours for scalar values (e.g. a per-vertex posterior sd).

    Args:
        values: (N,) scalars in any unit; NaN / inf get the map's lowest colour.
        cmap: name of a matplotlib sequential map (viridis: perceptually uniform,
            colour-blind safe, monotonic in lightness).
        limits: (lo, hi) of the scale; default the min and max of the finite values.
    Returns:
        (colours (N, 3) sRGB-encoded in [0, 1] -- what :func:`render_mesh_png`
        expects --, lo, hi), lo and hi in the unit of ``values``, for the caption or
        a colour bar.
    """
    import matplotlib as mpl

    v = np.asarray(values, dtype=np.float64).ravel()
    finite = v[np.isfinite(v)]
    if limits is not None:
        lo, hi = (float(x) for x in limits)
    elif finite.size:
        lo, hi = float(finite.min()), float(finite.max())
    else:
        lo, hi = 0.0, 1.0
    t = (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)
    t = np.clip(np.where(np.isfinite(t), t, 0.0), 0.0, 1.0)
    # matplotlib's maps are defined in display-encoded sRGB, as the renderer expects.
    return np.asarray(mpl.colormaps[cmap](t))[:, :3], lo, hi


# ---------------------------------------------------------------------------------
# Curves, estimates, bars


def convergence_figure(histories: Mapping[str, Sequence[float]], xlabel: str = "LM iteration",
                       ylabel: str = "energy (a.u.)",
                       title: str = "Energy against iteration",
                       first_iteration: int = 0) -> bytes:
    """Energy against iteration for named runs, log-scaled y.

    Args:
        histories: run name -> energies, entry k after ``first_iteration + k``
            iterations (by default entry 0 is the initial energy).  Non-positive and
            non-finite energies cannot be shown on a log axis and are left out.
        xlabel, ylabel: axis labels (give the energy's unit in ``ylabel``).
        title: figure title.
        first_iteration: iteration number of each history's first entry.
    Returns:
        PNG bytes.  Runs cycle through the Okabe-Ito colours and line styles; the
        legend is drawn for up to 12 runs.
    """
    if not histories:
        raise ValueError("convergence_figure needs at least one history")
    fig = _new_figure(6.4, 4.2)
    ax = fig.subplots()
    styles = ("-", "--", ":", "-.")
    any_positive = False
    for k, (name, energies) in enumerate(histories.items()):
        e = np.asarray(list(energies), dtype=np.float64).ravel()
        if e.size == 0:
            continue
        e = np.where(np.isfinite(e) & (e > 0), e, np.nan)
        any_positive |= bool(np.isfinite(e).any())
        it = np.arange(first_iteration, first_iteration + e.size)
        ax.plot(it, e, color=OKABE_ITO[k % len(OKABE_ITO)],
                ls=styles[(k // len(OKABE_ITO)) % len(styles)],
                marker=MARKERS[k % len(MARKERS)] if e.size <= 30 else None, ms=3.5,
                lw=1.5, label=str(name))
    if any_positive:
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no positive finite energies", transform=ax.transAxes,
                ha="center", va="center", color="0.4")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # iterations are whole numbers
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.grid(True, which="both", alpha=0.3)
    if 0 < len(histories) <= 12:
        ax.legend(fontsize=8, loc="best")
    return _png(fig)


def accuracy_figure(groups: Mapping[str, Mapping[str, tuple[float, float, float]]],
                    ylabel: str, title: str, xlabel: str = "condition",
                    connect: bool = False) -> bytes:
    """Point estimates with error bars per category, one series per method.

    Typical use: accuracy against noise level or frame count, each point the mean
    over subjects with its 95 % confidence interval (:func:`ahs.study.summary.mean_ci`).

    Args:
        groups: method -> {category: (mean, lo, hi)}.  Categories are placed on the
            x axis in order of first appearance; a method may lack some.  NaN lo/hi
            draws the point without a bar; NaN mean skips the point.
        ylabel: y label with unit, e.g. "joint error (mm)".
        title: figure title (say what the bars are, e.g. "95 % CI over subjects").
        xlabel: x label (e.g. "noise level (mm)").
        connect: join a method's points with a thin line (for ordered categories).
    Returns:
        PNG bytes; methods differ in Okabe-Ito colour and marker and are dodged
        sideways so that their bars do not overlap.
    Raises:
        ValueError: no data, or an interval that does not contain its mean.
    """
    if not groups:
        raise ValueError("accuracy_figure needs at least one method")
    categories: list[str] = []
    for per_cat in groups.values():
        for c in per_cat:
            if c not in categories:
                categories.append(c)
    if not categories:
        raise ValueError("accuracy_figure needs at least one category")
    n_methods = len(groups)
    span = 0.5  # total width of a category's dodge, in category units
    offsets = (np.linspace(-span / 2, span / 2, n_methods) if n_methods > 1 else np.zeros(1))
    fig = _new_figure(max(5.5, 1.1 * len(categories) + 3.0), 4.3)
    ax = fig.subplots()
    for k, (method, per_cat) in enumerate(groups.items()):
        xs, ms, lows, highs = [], [], [], []
        for c, est in per_cat.items():
            mean, lo, hi = (float(v) for v in est)
            if math.isnan(mean):
                continue
            if not (math.isnan(lo) or math.isnan(hi)) and not (lo - 1e-9 * abs(mean) <= mean
                                                               <= hi + 1e-9 * abs(mean)):
                raise ValueError(f"{method!r}/{c!r}: interval ({lo}, {hi}) does not contain "
                                 f"the mean {mean}")
            xs.append(categories.index(c) + offsets[k])
            ms.append(mean)
            lows.append(0.0 if math.isnan(lo) else mean - lo)
            highs.append(0.0 if math.isnan(hi) else hi - mean)
        colour = OKABE_ITO[k % len(OKABE_ITO)]
        ax.errorbar(xs, ms, yerr=[lows, highs], fmt=MARKERS[k % len(MARKERS)], color=colour,
                    ms=6, capsize=3.5, elinewidth=1.3, ls="-" if connect else "none",
                    lw=0.8, label=str(method))
    ax.set_xticks(range(len(categories)), [str(c) for c in categories],
                  rotation=30 if max(len(str(c)) for c in categories) > 8 else 0,
                  ha="right" if max(len(str(c)) for c in categories) > 8 else "center")
    ax.set_xlim(-0.6, len(categories) - 0.4)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _png(fig)


def bar_figure(values: Mapping[str, float], ylabel: str, title: str,
               xlabel: str | None = None,
               errors: Mapping[str, tuple[float, float]] | None = None,
               value_format: str = ".3g") -> bytes:
    """A bar per named value (e.g. wall-clock time per stage), labelled with its value.

    Args:
        values: name -> value, drawn in the given order.
        ylabel: y label with unit, e.g. "wall-clock time (s)".
        title: figure title.
        xlabel: optional x label.
        errors: optional name -> (lo, hi) interval drawn as an error bar.
        value_format: format spec of the value printed above each bar.
    Returns:
        PNG bytes.
    """
    if not values:
        raise ValueError("bar_figure needs at least one value")
    names = [str(k) for k in values]
    v = np.array([float(x) for x in values.values()])
    fig = _new_figure(max(5.0, 0.8 * len(names) + 2.5), 4.0)
    ax = fig.subplots()
    x = np.arange(len(names))
    yerr = None
    if errors:
        lo = [v[i] - errors[n][0] if n in errors else 0.0 for i, n in enumerate(values)]
        hi = [errors[n][1] - v[i] if n in errors else 0.0 for i, n in enumerate(values)]
        yerr = [lo, hi]
    bars = ax.bar(x, np.nan_to_num(v), yerr=yerr, color=OKABE_ITO[0], edgecolor="black",
                  linewidth=0.6, capsize=3)
    ax.bar_label(bars, labels=["n/a" if not math.isfinite(val) else format(val, value_format)
                               for val in v], padding=2, fontsize=8)
    long = max(len(n) for n in names) > 8
    ax.set_xticks(x, names, rotation=30 if long else 0, ha="right" if long else "center")
    ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=11)
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    ax.margins(y=0.12)  # room for the value labels
    return _png(fig)


# ---------------------------------------------------------------------------------
# Statistics
