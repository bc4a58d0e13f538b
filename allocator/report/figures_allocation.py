"""Figures of the allocation stage: the least-cost front with the named schemes."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from allocator.report.io import save_figure


def pareto_figure(front: Sequence, schemes: Mapping[str, Mapping[str, float]], path: str | Path, *, radius: float,
                  target: float | None = None, optimum: tuple[float, float] | None = None) -> Path:
    """Least cost against the target (a staircase), with the named schemes as points.

    ``target`` draws the probability target as a vertical line; ``optimum`` (achieved P,
    cost) marks the least-cost design at that target. The legend sits outside the axes,
    clear of the staircase and the points.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    pts = [(p.target, p.cost, p.result.probability) for p in front if p.feasible]
    if pts:
        t, c, achieved = zip(*pts)
        ax.step(t, c, where="post", color="tab:blue", label="least cost for target p*")
        ax.plot(achieved, c, "o", color="tab:blue", ms=4, label="achieved P of each optimum")
    for name, s in schemes.items():
        ax.plot(s["probability"], s["cost"], "s", ms=7, label=f"{name} (P {s['probability']:.3f})")
    if target is not None:
        ax.axvline(target, color="0.3", ls=":", lw=1.2, label=f"target P ≥ {target:g}")
    if optimum is not None:
        ax.plot(optimum[0], optimum[1], "*", color="tab:red", ms=15, mec="black", mew=0.6, zorder=6,
                label=f"optimum: cost {optimum[1]:.1f}, P {optimum[0]:.4f}")
    ax.set_xlabel(f"probability P($e_v$ ≤ {radius:g} mm)")
    ax.set_ylabel("cost (model's relative units)")
    ax.set_title("Least cost against the probability target")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120, bbox_inches="tight")  # "tight" keeps the outside legend
    plt.close(fig)
    return out
