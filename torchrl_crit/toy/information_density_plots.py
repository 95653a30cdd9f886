"""Figures of the information-density experiment (matplotlib, Agg backend, atomic PNG writes)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from torchrl_crit.core.io import atomic_path

__all__ = ["FIGURES", "write_figures"]

#: File names of the figures, in the order they are written.
FIGURES = (
    "metrics.png",
    "per_region_accuracy.png",
    "decision_boundaries.png",
    "learning_dynamics.png",
    "per_seed_scatter.png",
)

_COLORS = {"pool_a": "#1f77b4", "pool_b": "#d62728"}
_LABELS = {"pool_a": "Pool A (1 crit x 10)", "pool_b": "Pool B (10 crit x 1)"}


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    return path


def write_figures(
    results: dict[str, Any],
    maps: dict[str, list[np.ndarray]],
    pools: tuple[Any, Any],
    scenarios: Any,
    config: Any,
    output_dir: Path,
) -> list[Path]:
    """Write the five figures of :data:`FIGURES` into ``output_dir`` and return their paths.

    Args:
        results: the results dict of :func:`~torchrl_crit.toy.information_density.run_experiment`.
        maps: per pool, the probability maps of every seed (``[grid, grid]`` each).
        pools: Pool A and Pool B of the first seed (drawn on the boundary maps).
        scenarios: the scenario geometry.
        config: the experiment config.
        output_dir: destination folder.

    Returns:
        The written paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    metrics = ("unseen_critical_acc", "critical_acc", "nominal_acc")
    names = ("unseen critical", "all critical", "nominal")

    # 1. the three main metrics as bars with error bars
    fig, ax = plt.subplots(figsize=(6.5, 4))
    xs = np.arange(len(metrics))
    for k, pool in enumerate(("pool_a", "pool_b")):
        means = [results[pool][m]["mean"] for m in metrics]
        stds = [results[pool][m]["std"] for m in metrics]
        ax.bar(xs + (k - 0.5) * 0.38, means, 0.38, yerr=stds, capsize=4, color=_COLORS[pool], label=_LABELS[pool])
    for i, m in enumerate(metrics):
        p = results["tests"][m]["p_value"]
        ax.text(i, 1.03, f"p={p:.2g}", ha="center", fontsize=8)
    ax.set_xticks(xs, names)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("accuracy")
    ax.set_title(f"Information density ({results['seeds']} seeds, mean +- sd)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8)
    written.append(_save(fig, output_dir / FIGURES[0]))
    plt.close(fig)

    # 2. per-region accuracy
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    regions = np.arange(len(results["pool_a"]["per_region_acc"]["mean"]))
    for k, pool in enumerate(("pool_a", "pool_b")):
        acc = results[pool]["per_region_acc"]
        ax.bar(regions + (k - 0.5) * 0.38, acc["mean"], 0.38, yerr=acc["std"], capsize=3,
               color=_COLORS[pool], label=_LABELS[pool])
    seen = results["pool_a_critical_region"]
    ax.axvspan(seen - 0.5, seen + 0.5, color="0.85", zorder=0, label="seen by Pool A")
    ax.set_xticks(regions)
    ax.set_xlabel("critical region")
    ax.set_ylabel("accuracy")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, ncol=3, loc="lower center")
    written.append(_save(fig, output_dir / FIGURES[1]))
    plt.close(fig)

    # 3. decision boundaries of both pools (mean over seeds) and their difference
    extent = (-4, 4, -5.5, 5.5)
    mean_a, mean_b = np.mean(maps["pool_a"], 0), np.mean(maps["pool_b"], 0)
    fig, axes = plt.subplots(1, 3, figsize=(13, 5.2))
    centres = scenarios.critical_centres.numpy()
    for ax, pool, img in ((axes[0], "pool_a", mean_a), (axes[1], "pool_b", mean_b)):
        im = ax.imshow(img, origin="lower", extent=extent, cmap="coolwarm", vmin=0, vmax=1, aspect="auto")
        ax.contour(np.linspace(-4, 4, img.shape[1]), np.linspace(-5.5, 5.5, img.shape[0]), img,
                   levels=[0.5], colors="k", linewidths=1)
        pts = pools[0 if pool == "pool_a" else 1]
        ax.scatter(pts.x[:, 0], pts.x[:, 1], c=pts.y, cmap="coolwarm", vmin=0, vmax=1, s=10,
                   edgecolors="k", linewidths=0.3)
        for j, (cx, cy) in enumerate(centres):
            ax.add_patch(plt.Circle((cx, cy), config.critical_radius, fill=False, ls="--", lw=0.8,
                                    color="k" if j != seen else "lime"))
        ax.set_xlim(extent[:2])
        ax.set_ylim(extent[2:])
        ax.set_title(f"{_LABELS[pool]}\nP(y=1), mean over seeds", fontsize=10)
    fig.colorbar(im, ax=axes[:2], fraction=0.025)
    diff = mean_b - mean_a
    lim = max(float(np.abs(diff).max()), 1e-6)
    im = axes[2].imshow(diff, origin="lower", extent=extent, cmap="PiYG", vmin=-lim, vmax=lim, aspect="auto")
    for cx, cy in centres:
        axes[2].add_patch(plt.Circle((cx, cy), config.critical_radius, fill=False, ls="--", lw=0.8))
    axes[2].set_title("difference B - A\n(green: B says 1 more)", fontsize=10)
    fig.colorbar(im, ax=axes[2], fraction=0.046)
    written.append(_save(fig, output_dir / FIGURES[2]))
    plt.close(fig)

    # 4. learning dynamics with bands
    fig, ax = plt.subplots(figsize=(6.5, 4))
    epochs = np.array(results["learning_curve"]["epochs"])
    for pool in ("pool_a", "pool_b"):
        curves = np.array(results["learning_curve"][pool])
        mean, std = curves.mean(0), curves.std(0, ddof=1) if len(curves) > 1 else np.zeros(curves.shape[1])
        ax.plot(epochs, mean, color=_COLORS[pool], label=_LABELS[pool])
        ax.fill_between(epochs, mean - std, mean + std, color=_COLORS[pool], alpha=0.2)
    ax.set_xlabel("epoch")
    ax.set_ylabel("unseen-critical accuracy")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    written.append(_save(fig, output_dir / FIGURES[3]))
    plt.close(fig)

    # 5. per-seed scatter against y = x
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    a = [r["unseen_critical_acc"] for r in results["per_seed"]["pool_a"]]
    b = [r["unseen_critical_acc"] for r in results["per_seed"]["pool_b"]]
    ax.scatter(a, b, color="k", s=25)
    ax.plot([0, 1], [0, 1], "--", color="0.5")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("Pool A unseen-critical accuracy")
    ax.set_ylabel("Pool B unseen-critical accuracy")
    ax.set_title("per seed (above the line: B better)")
    written.append(_save(fig, output_dir / FIGURES[4]))
    plt.close(fig)
    return written
