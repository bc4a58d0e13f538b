"""PNG figures of the workspace, sensitivity and sampling results.

Each function takes result objects (or plain named arrays), writes one PNG and returns
its path. The Agg backend is selected on first use, so nothing here opens a window.
Figure numbers follow the paper: Fig. 3 error vs part angle, Fig. 4 error vs z and x,
Fig. 5 station comparison, Fig. 6 sensitivities, Figs. 7–8 histograms.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from allocator.errors import AllocatorError

if TYPE_CHECKING:
    from allocator.analysis.sensitivity import Convergence, Sensitivity, VarianceContributions
    from allocator.analysis.orientation import OrientationSweep
    from allocator.analysis.workspace import ErrorMap, StationComparison, Sweep

_COLOURS = {"x": "tab:blue", "y": "tab:orange", "z": "tab:green", "v": "black"}
_DPI = 150
_TITLE_WIDTH = 110  # characters per title line: a long title wraps instead of widening the figure


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only: never a window, also on headless machines
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=_DPI, bbox_inches="tight")
    _pyplot().close(fig)
    return out


def _var_label(sweep: "Sweep") -> str:
    return f"{sweep.variable} ({sweep.unit})"


def _fixed_text(fixed: Mapping[str, float], units: Mapping[str, str] | None = None) -> str:
    units = units or {}
    return ", ".join(f"{k} = {v:.4g}" + (f" {units[k]}" if units.get(k) else "") for k, v in fixed.items())


def _legend_below(ax: Any, ncol: int = 4) -> Any:
    """A legend under the axes (below the x label), so that it never covers a curve."""
    return ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=ncol, fontsize=8, frameon=False)


def _components(ax: Any, sweep: "Sweep", *, with_ev: bool = False) -> None:
    for k in ("x", "y", "z"):
        ax.plot(sweep.values, sweep.component(k), color=_COLOURS[k], label=f"$e_{k}$")
    if with_ev:
        ax.plot(sweep.values, sweep.ev, color=_COLOURS["v"], ls="--", label="$e_v$")
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_xlabel(_var_label(sweep))
    ax.set_ylabel("error (mm)")
    ax.grid(alpha=0.3)
    _legend_below(ax)


def fig3(sweep_c: "Sweep", path: str | Path, *, units: Mapping[str, str] | None = None,
         peak: tuple[float, float] | None = None) -> Path:
    """Error vs the part angle: (a) e_x, e_y, e_z; (b) e_v with its maximum marked.

    ``peak`` (value of the swept variable, e_v) is the refined max-error pose, marked instead
    of the largest grid point of the sweep so that figure and report name the same angle.
    """
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    _components(a, sweep_c)
    a.set_title(f"(a) error components (mm), station {sweep_c.station}", fontsize=10)
    b.plot(sweep_c.values, sweep_c.ev, color=_COLOURS["v"], label="$e_v$")
    if peak is None:
        i = int(np.argmax(sweep_c.ev))
        peak, what = (float(sweep_c.values[i]), float(sweep_c.ev[i])), "largest sampled"
    else:
        what = "max-error pose"
    b.plot(peak[0], peak[1], "o", color="tab:red", clip_on=False, zorder=5,
           label=f"{what}: {peak[1]:.4f} mm at {sweep_c.variable} = {peak[0]:.1f} {sweep_c.unit}")
    b.set_xlabel(_var_label(sweep_c))
    b.set_ylabel("$e_v$ (mm)")
    b.set_title("(b) volumetric error $e_v$ (mm)", fontsize=10)
    b.grid(alpha=0.3)
    _legend_below(b, ncol=2)
    if sweep_c.unit == "deg":
        for ax in (a, b):
            ax.set_xticks(np.arange(0, 361, 45))
    fig.suptitle(f"Error vs {sweep_c.variable} ({sweep_c.unit}), others fixed at "
                 f"{_fixed_text(sweep_c.fixed, units)}", fontsize=10)
    return _save(fig, path)


def fig3b_orientation(sweep: "OrientationSweep", path: str | Path, *, units: Mapping[str, str] | None = None) -> Path:
    """Angular error of the tool frame against one variable (the paper's Fig. 3(b)).

    (a) ε_x, ε_y, ε_z (µrad, part frame) with the maxima of ε_x and ε_y marked;
    (b) the tool-axis deviation (µrad).
    """
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    urad = sweep.eps * 1e6
    for j, k in enumerate(("x", "y", "z")):
        a.plot(sweep.values, urad[:, j], color=_COLOURS[k], label=f"$\\varepsilon_{k}$")
    for j, k in enumerate(("x", "y")):
        if np.ptp(urad[:, j]) <= 1e-9 * max(1.0, float(np.max(np.abs(urad[:, j])))):
            continue  # constant along the sweep: it has no place of its maximum
        i = int(np.argmax(urad[:, j]))
        a.plot(sweep.values[i], urad[i, j], "o", color=_COLOURS[k],
               label=f"max $\\varepsilon_{k}$ at {sweep.values[i]:.0f} {sweep.unit}")
    a.axhline(0.0, color="0.6", lw=0.6)
    a.set_xlabel(f"{sweep.variable} ({sweep.unit})")
    a.set_ylabel("orientation error (µrad)")
    a.set_title(f"(a) angular error of the tool frame, station {sweep.station}", fontsize=10)
    a.grid(alpha=0.3)
    _legend_below(a, ncol=3)
    b.plot(sweep.values, sweep.deviation * 1e6, color=_COLOURS["v"], label="tool-axis deviation")
    b.set_xlabel(f"{sweep.variable} ({sweep.unit})")
    b.set_ylabel("deviation (µrad)")
    b.set_title("(b) angle between actual and nominal tool axis", fontsize=10)
    b.grid(alpha=0.3)
    _legend_below(b, ncol=1)
    if sweep.unit == "deg" and sweep.values.min() >= 0 and sweep.values.max() <= 360:
        for ax in (a, b):
            ax.set_xticks(np.arange(0, 361, 45))
    fig.suptitle(f"Orientation error (µrad) vs {sweep.variable} ({sweep.unit}), others fixed at "
                 f"{_fixed_text(sweep.fixed, units)}", fontsize=10)
    return _save(fig, path)


def fig4(sweep_first: "Sweep", sweep_second: "Sweep", path: str | Path, *,
         units: Mapping[str, str] | None = None) -> Path:
    """Error components and e_v along two linear axes (the paper: vs z, vs x)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, sw, tag in zip(axes, (sweep_first, sweep_second), "ab"):
        _components(ax, sw, with_ev=True)
        ax.set_title(f"({tag}) error (mm) vs {sw.variable} ({sw.unit}), station {sw.station}\n"
                     f"(others fixed at {_fixed_text(sw.fixed, units)})", fontsize=9)
    return _save(fig, path)


def fig5(comparison: "StationComparison", path: str | Path, *, include_ev: bool = False) -> Path:
    """Per-station bars of max |e_x|, |e_y|, |e_z| (and optionally e_v) over the workspace."""
    plt = _pyplot()
    keys = ["x", "y", "z"] + (["v"] if include_ev else [])
    stations = comparison.stations
    pos = np.arange(len(stations))
    width = 0.8 / len(keys)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(stations) + 2), 4))
    for j, k in enumerate(keys):
        vals = [comparison.maxima[s][k] for s in stations]
        label = "$e_v$" if k == "v" else f"max $|e_{k}|$"
        ax.bar(pos + (j - (len(keys) - 1) / 2) * width, vals, width, color=_COLOURS[k], label=label)
    ax.set_xticks(pos)
    ax.set_xticklabels(stations)
    ax.set_xlabel("station (motion chain)")
    ax.set_ylabel("maximum over the workspace (mm)")
    ax.set_title(f"Largest error per station ({comparison.design_text})", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def _bars(ax: Any, values: Mapping[str, float], *, ylabel: str, title: str, colour: str) -> None:
    names = list(values)
    vals = np.array([values[n] for n in names])
    ax.bar(np.arange(len(names)), np.abs(vals), color=[colour if v >= 0 else "tab:red" for v in vals])
    ax.set_xticks(np.arange(len(names)))
    ax.set_xticklabels(names, rotation=70, ha="right", fontsize=7)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)


def fig6(sensitivity: "Sensitivity", path: str | Path) -> Path:
    """Bars of |S_k|: (a) linear parameters, (b) angular parameters (red = negative S_k)."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.5))
    _bars(a, sensitivity.linear, ylabel="$|S_k|$ (mm/mm)", title="(a) linear error sensitivity", colour="tab:blue")
    _bars(b, sensitivity.angular, ylabel="$|S_k|$ (mm/rad)", title="(b) angular error sensitivity", colour="tab:purple")
    fig.suptitle(
        f"Workspace-averaged sensitivity of $e_v$ (Eq. 6), station {sensitivity.station}, "
        f"{sensitivity.rule_text}; red bars: negative $S_k$",
        fontsize=10,
    )
    return _save(fig, path)


def error_map_figure(emap: "ErrorMap", path: str | Path, *, units: Mapping[str, str] | None = None,
                     peak: tuple[Mapping[str, float], float] | None = None) -> Path:
    """Heat map of e_v over two variables, the maximum marked.

    ``peak`` (pose, e_v) is the refined max-error pose, marked instead of the largest grid
    node so that the map names the same pose as the report; the axes get a margin so that
    a maximum on the edge of the range is drawn whole.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 5))
    mesh = ax.pcolormesh(emap.values_b, emap.values_a, emap.ev, shading="auto", cmap="viridis")
    cbar = fig.colorbar(mesh, ax=ax)
    cbar.set_label("$e_v$ (mm)")
    if peak is None:
        i, j = np.unravel_index(int(np.argmax(emap.ev)), emap.ev.shape)
        at_a, at_b, value, what = float(emap.values_a[i]), float(emap.values_b[j]), float(emap.ev[i, j]), "largest node"
    else:
        at_a, at_b, value, what = float(peak[0][emap.var_a]), float(peak[0][emap.var_b]), float(peak[1]), "max-error pose"
    ax.plot(at_b, at_a, "x", color="tab:red", ms=10, mew=2, clip_on=False, zorder=5)
    for values, setter in ((emap.values_b, ax.set_xlim), (emap.values_a, ax.set_ylim)):
        lo, hi = float(np.min(values)), float(np.max(values))
        pad = 0.04 * (hi - lo or 1.0)
        setter(lo - pad, hi + pad)
    ua, ub = emap.units[emap.var_a], emap.units[emap.var_b]
    ax.set_xlabel(f"{emap.var_b} ({ub})")
    ax.set_ylabel(f"{emap.var_a} ({ua})")
    ax.set_title(
        f"$e_v$ (mm), station {emap.station} ({_fixed_text(emap.fixed, units)})\n"
        f"red ×: {what}, {value:.4f} mm at {emap.var_a} = {at_a:.4g} {ua}, {emap.var_b} = {at_b:.4g} {ub}",
        fontsize=9,
    )
    return _save(fig, path)


def variance_figure(contributions: "VarianceContributions", path: str | Path, *, top: int | None = 15,
                    scheme: str | None = None, units: Mapping[str, str] | None = None) -> Path:
    """Bars of the variance contributions c_k (percent): per parameter and per component.

    ``scheme`` names the grades in the title (e.g. ``"way2 with worm gear=5"``); without it a
    grade mapping is named by its values, wrapped so that the figure width stays bounded.
    """
    plt = _pyplot()
    ranked = contributions.ranking(top)
    comps = sorted(contributions.by_component.items(), key=lambda kv: kv[1], reverse=True)
    # Constrained layout keeps panel (b)'s long component names clear of panel (a)'s frame.
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, max(3.5, 0.28 * len(ranked) + 1.5)),
                               gridspec_kw={"width_ratios": [3, 2]}, layout="constrained")
    a.barh(np.arange(len(ranked))[::-1], [v for _, v in ranked], color="tab:blue")
    a.set_yticks(np.arange(len(ranked))[::-1])
    a.set_yticklabels([k for k, _ in ranked], fontsize=8)
    a.set_xlabel("share of E‖e‖² (%)")
    a.set_title(f"(a) parameters (top {len(ranked)})", fontsize=10)
    a.grid(axis="x", alpha=0.3)
    b.barh(np.arange(len(comps))[::-1], [v for _, v in comps], color="tab:green")
    b.set_yticks(np.arange(len(comps))[::-1])
    b.set_yticklabels([k for k, _ in comps], fontsize=8)
    b.set_xlabel("share of E‖e‖² (%)")
    b.set_title("(b) components", fontsize=10)
    b.grid(axis="x", alpha=0.3)
    if scheme is None:
        scheme = (contributions.scheme if isinstance(contributions.scheme, str)
                  else ", ".join(f"{k}={v}" for k, v in contributions.scheme.items()))
    title = (f"Variance contributions, station {contributions.station}, scheme {scheme}, "
             f"pose {_fixed_text(contributions.pose, units)}; E‖e‖² = {contributions.total:.3g} mm²")
    fig.suptitle(textwrap.fill(title, width=_TITLE_WIDTH), fontsize=10)
    return _save(fig, path)


def convergence_figure(conv: "Convergence", path: str | Path) -> Path:
    """Largest change of S_k between successive Gauss–Legendre levels (log scale)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    tup = ["(" + ",".join(str(n) for n in lv.values()) + ")" for lv in conv.levels]
    labels = [f"{a}→{b}" for a, b in zip(tup, tup[1:])]
    ax.semilogy(np.arange(len(labels)), np.maximum(conv.max_abs_change, 1e-300), "o-")
    if conv.max_standard_error is not None:
        # The standard error of the finer level of each pair: the change should be of its size.
        ax.semilogy(np.arange(len(labels)), np.maximum(conv.max_standard_error[1:], 1e-300), "s--",
                    label="max standard error (finer level)")
        ax.legend(fontsize=8)
    ax.set_xticks(np.arange(len(labels)))
    ax.set_xticklabels(labels, fontsize=8)
    ax.set_xlabel("Sobol points per scramble" if conv.max_standard_error is not None
                  else f"nodes per variable ({', '.join(conv.levels[0].keys())})")
    ax.set_ylabel("max$_k$ |ΔS$_k$| (mm/mm or mm/rad)")
    ax.set_title(f"Convergence of Eq. (6), station {conv.station}", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def histogram_parameters(
    samples: Mapping[str, np.ndarray],
    path: str | Path,
    *,
    bins: int = 40,
    units: Mapping[str, str] | None = None,
    columns: int = 4,
    title: str = "Sampled error parameters",
) -> Path:
    """One histogram per sampled parameter (the paper's Fig. 7).

    Samples are in the internal units (mm, rad) and are drawn in µm and µrad (angular
    parameters: names ending in ax, ay, az), which keeps the axes free of 1e-4 offsets.
    ``units`` maps a name to a unit label for data already in that unit (no conversion).
    A long ``title`` is wrapped.
    """
    if not samples:
        raise AllocatorError("histogram_parameters: found no samples; allowed: a mapping name → array")
    plt = _pyplot()
    names = list(samples)
    cols = max(1, min(int(columns), len(names)))
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.5 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        data = np.asarray(samples[name], dtype=float).ravel()
        unit = (units or {}).get(name)
        if unit is None:
            angular = name.rsplit(".", 1)[-1] in ("ax", "ay", "az")
            unit, data = ("µrad", data * 1e6) if angular else ("µm", data * 1e3)
        ax.hist(data, bins=bins, color="tab:blue", alpha=0.8)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel(f"value ({unit})", fontsize=7)
        ax.set_ylabel("count", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(textwrap.fill(title, width=_TITLE_WIDTH), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def histogram_volumetric(
    ev: Sequence[float] | np.ndarray,
    radius: float,
    path: str | Path,
    *,
    bins: int = 60,
    title: str = "Volumetric error of the samples",
) -> Path:
    """Histogram of sampled e_v with the radius r marked and the share within r (Fig. 8)."""
    data = np.asarray(ev, dtype=float).ravel()
    if data.size == 0:
        raise AllocatorError("histogram_volumetric: found no samples; allowed: at least one e_v value")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.hist(data, bins=bins, color="tab:blue", alpha=0.8, label=f"{data.size:,d} samples")
    share = float(np.mean(data <= radius))
    ax.axvline(radius, color="tab:red", lw=2, label=f"r = {radius:g} mm: {100 * share:.1f} % within")
    ax.set_xlabel("$e_v$ (mm)")
    ax.set_ylabel("count")
    ax.set_title(textwrap.fill(title, width=70), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)
