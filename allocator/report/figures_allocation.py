"""Figures of the allocation stage: the least-cost front with the named schemes."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from allocator.report.io import save_figure


def pareto_figure(front: Sequence, schemes: Mapping[str, Mapping[str, float]], path: str | Path, *, radius: float) -> Path:
    """Least cost against the target (a staircase), with the named schemes as points."""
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
    ax.set_xlabel(f"probability P(e_v <= {radius:g} mm)")
    ax.set_ylabel("cost (model units)")
    ax.set_title("Least-cost grades against the probability target")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out
