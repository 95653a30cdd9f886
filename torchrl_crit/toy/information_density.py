r"""The information-density experiment of the paper's supplementary (METHOD.md, last section).

Why does criticality-guided sampling help although the training objective stays unbiased? It
raises the number of *distinct* failure scenarios in the pool, not the share of critical samples.
Two pools with the same critical:nominal ratio (10:100) and size (110) are compared:

- Pool A: 1 critical scenario x 10 draws + 10 nominal scenarios x 10 draws;
- Pool B: 10 critical scenarios x 1 draw + 1 nominal scenario x 100 draws;

Pool A's critical scenario is one of Pool B's ten. An MLP ``2 -> 128 -> 128 -> 1`` (BatchNorm,
ReLU) is trained on each with BCE, 500 epochs of full-batch AdamW (lr 3e-3, wd 1e-5), for 10
seeds; the primary metric is accuracy on the 9 critical regions Pool A never saw, compared by a
paired t-test across seeds with Cohen's d of the paired differences
(:math:`d = \bar\Delta / s_\Delta`).

The geometry (documented in :class:`DensityConfig`): the true label is ``sign(x)`` except inside
10 small "exception" discs centred along ``x ~ 0`` whose labels alternate and violate
``sign(x)``. Nominal scenarios are Gaussian blobs whose draws are resampled outside the exception
discs, so every point has one well-defined label.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import stats
from torch import nn
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json, atomic_write_text

__all__ = [
    "DensityConfig",
    "Pool",
    "Scenarios",
    "build_pools",
    "draw_critical",
    "draw_nominal",
    "main",
    "make_classifier",
    "make_scenarios",
    "run_experiment",
    "train_classifier",
]


@dataclass
class DensityConfig:
    """Settings of the experiment; the defaults reproduce the paper's specification.

    Geometry (the paper gives only the pool structure; these choices make the task well posed):
    10 exception discs centred at ``(+-critical_offset, y_j)``, ``y_j`` evenly spaced on
    ``[-critical_y_extent, critical_y_extent]``; disc ``j`` has label ``j % 2 == 1`` on the
    ``x < 0`` side (label 1 at ``x = -offset``, label 0 at ``x = +offset``), the opposite of
    ``sign(x)``. A critical scenario draws from ``N(centre, critical_std^2 I)`` truncated to its
    disc of radius ``critical_radius``. Nominal scenarios are blobs ``N(centre, nominal_std^2 I)``
    on a 5 x 2 grid of centres (x in ``nominal_x``, y in ``nominal_y``); Pool B's single nominal
    scenario is a broad blob at the origin (``pool_b_nominal_std``) so that its 100 draws show
    both sides of the rule, as Pool A's ten do together. Nominal draws falling inside an exception
    disc are redrawn.

    Args:
        seeds: number of seeds (paper: 10).
        epochs: full-batch AdamW epochs (paper: 500).
        lr: learning rate (paper: 3e-3).
        weight_decay: AdamW weight decay (paper: 1e-5).
        hidden: hidden widths (paper: 128, 128).
        num_critical: number of exception scenarios (paper: 10).
        critical_draws_a: draws of Pool A's one critical scenario (paper: 10).
        nominal_scenarios_a: nominal scenarios of Pool A (paper: 10).
        nominal_draws_a: draws per nominal scenario of Pool A (paper: 10).
        critical_draws_b: draws per critical scenario of Pool B (paper: 1).
        nominal_draws_b: draws of Pool B's one nominal scenario (paper: 100).
        pool_a_critical: index of the critical scenario Pool A shares with Pool B.
        test_draws: fresh test draws per region.
        eval_every: epochs between points of the learning curve.
        grid_size: resolution of the decision-boundary maps.
        base_seed: seed ``s`` of run ``i`` is ``base_seed + i``.
    """

    seeds: int = 10
    epochs: int = 500
    lr: float = 3e-3
    weight_decay: float = 1e-5
    hidden: tuple[int, ...] = (128, 128)
    num_critical: int = 10
    critical_draws_a: int = 10
    nominal_scenarios_a: int = 10
    nominal_draws_a: int = 10
    critical_draws_b: int = 1
    nominal_draws_b: int = 100
    pool_a_critical: int = 4
    critical_offset: float = 0.35
    critical_std: float = 0.12
    critical_radius: float = 0.3
    critical_y_extent: float = 4.5
    nominal_x: tuple[float, ...] = (-3.0, -1.5, 0.0, 1.5, 3.0)
    nominal_y: tuple[float, ...] = (-2.5, 2.5)
    nominal_std: float = 1.0
    pool_b_nominal_std: float = 2.0
    test_draws: int = 200
    eval_every: int = 5
    grid_size: int = 160
    base_seed: int = 0

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        self.nominal_x = tuple(float(v) for v in self.nominal_x)
        self.nominal_y = tuple(float(v) for v in self.nominal_y)
        if self.seeds < 2:
            raise ValueError("seeds must be >= 2: the paired t-test needs at least two seeds")
        if self.epochs < 1 or self.eval_every < 1:
            raise ValueError("epochs and eval_every must be >= 1")
        if not 0 <= self.pool_a_critical < self.num_critical:
            raise ValueError(f"pool_a_critical must index one of the {self.num_critical} critical scenarios")
        if len(self.nominal_x) * len(self.nominal_y) != self.nominal_scenarios_a:
            raise ValueError(
                f"the nominal grid has {len(self.nominal_x) * len(self.nominal_y)} centres but "
                f"nominal_scenarios_a = {self.nominal_scenarios_a}"
            )
        ratio_a = self.critical_draws_a / (self.nominal_scenarios_a * self.nominal_draws_a)
        ratio_b = self.num_critical * self.critical_draws_b / self.nominal_draws_b
        if not math.isclose(ratio_a, ratio_b):
            raise ValueError(
                f"the pools must share the critical:nominal ratio (A {ratio_a:.3g}, B {ratio_b:.3g})"
            )
        if self.critical_radius >= self.critical_offset:
            raise ValueError(
                "critical_radius must be < critical_offset so that each exception disc lies on one "
                "side of x = 0 (and its label violates sign(x) everywhere in it)"
            )


@dataclass(frozen=True)
class Scenarios:
    """Centres and labels of all scenarios."""

    critical_centres: torch.Tensor  # [num_critical, 2]
    critical_labels: torch.Tensor  # [num_critical]
    nominal_centres: torch.Tensor  # [nominal_scenarios_a, 2]
    pool_b_nominal_centre: torch.Tensor  # [2]


@dataclass
class Pool:
    """A training pool: points, labels and where each point came from."""

    x: torch.Tensor
    y: torch.Tensor
    kind: list[str] = field(default_factory=list)  # "critical" or "nominal" per point
    scenario: list[int] = field(default_factory=list)  # scenario index per point (per kind)

    @property
    def critical_scenarios(self) -> set[int]:
        return {s for k, s in zip(self.kind, self.scenario, strict=True) if k == "critical"}

    def count(self, kind: str) -> int:
        return sum(k == kind for k in self.kind)


def make_scenarios(config: DensityConfig) -> Scenarios:
    """The fixed scenario geometry of ``config`` (no randomness)."""
    ys = torch.linspace(-config.critical_y_extent, config.critical_y_extent, config.num_critical)
    side = torch.tensor([1.0 if j % 2 == 0 else -1.0 for j in range(config.num_critical)])
    centres = torch.stack([side * config.critical_offset, ys], dim=-1)
    labels = (side < 0).float()  # x > 0 would be 1 under sign(x): the exception flips it
    nominal = torch.tensor([[x, y] for y in config.nominal_y for x in config.nominal_x])
    return Scenarios(centres, labels, nominal, torch.zeros(2))


def _inside_any_disc(points: torch.Tensor, scenarios: Scenarios, radius: float) -> torch.Tensor:
    return (torch.cdist(points, scenarios.critical_centres) < radius).any(-1)


def draw_critical(
    scenarios: Scenarios, index: int, n: int, config: DensityConfig, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` draws of critical scenario ``index`` (Gaussian truncated to its disc) and labels."""
    centre = scenarios.critical_centres[index]
    out = torch.empty(0, 2)
    while len(out) < n:
        cand = centre + config.critical_std * torch.randn(4 * n, 2, generator=generator)
        keep = (cand - centre).norm(dim=-1) < config.critical_radius
        out = torch.cat([out, cand[keep]])
    return out[:n], scenarios.critical_labels[index].repeat(n)


def draw_nominal(
    centre: torch.Tensor, std: float, n: int, scenarios: Scenarios, config: DensityConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` draws of a nominal blob, redrawn outside the exception discs; labels ``x > 0``."""
    out = torch.empty(0, 2)
    while len(out) < n:
        cand = centre + std * torch.randn(2 * n, 2, generator=generator)
        out = torch.cat([out, cand[~_inside_any_disc(cand, scenarios, config.critical_radius)]])
    out = out[:n]
    return out, (out[:, 0] > 0).float()


def build_pools(config: DensityConfig, seed: int) -> tuple[Pool, Pool]:
    """Pool A and Pool B of one seed (independent draws from a generator seeded by ``seed``)."""
    scenarios = make_scenarios(config)
    g = torch.Generator().manual_seed(seed)
    parts_a: list[tuple[torch.Tensor, torch.Tensor, str, int]] = []
    parts_a.append((*draw_critical(scenarios, config.pool_a_critical, config.critical_draws_a, config, g),
                    "critical", config.pool_a_critical))
    for k in range(config.nominal_scenarios_a):
        parts_a.append((*draw_nominal(scenarios.nominal_centres[k], config.nominal_std,
                                      config.nominal_draws_a, scenarios, config, g), "nominal", k))
    parts_b = [
        (*draw_critical(scenarios, j, config.critical_draws_b, config, g), "critical", j)
        for j in range(config.num_critical)
    ]
    parts_b.append((*draw_nominal(scenarios.pool_b_nominal_centre, config.pool_b_nominal_std,
                                  config.nominal_draws_b, scenarios, config, g), "nominal",
                    config.nominal_scenarios_a))

    def assemble(parts):
        return Pool(
            x=torch.cat([p[0] for p in parts]), y=torch.cat([p[1] for p in parts]),
            kind=[p[2] for p in parts for _ in range(len(p[0]))],
            scenario=[p[3] for p in parts for _ in range(len(p[0]))],
        )

    return assemble(parts_a), assemble(parts_b)


def make_classifier(hidden: tuple[int, ...] = (128, 128)) -> nn.Sequential:
    """MLP ``2 -> 128 -> 128 -> 1`` with BatchNorm and ReLU after each hidden linear layer."""
    layers: list[nn.Module] = []
    width = 2
    for h in hidden:
        layers += [nn.Linear(width, h), nn.BatchNorm1d(h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, 1))
    return nn.Sequential(*layers)


@torch.no_grad()
def _accuracy(model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> float:
    model.eval()
    pred = (model(x).squeeze(-1) > 0).float()
    return float((pred == y).float().mean())


def _test_sets(config: DensityConfig, seed: int) -> dict[str, Any]:
    scenarios = make_scenarios(config)
    g = torch.Generator().manual_seed(10_000 + seed)
    critical = [draw_critical(scenarios, j, config.test_draws, config, g) for j in range(config.num_critical)]
    nominal = [
        draw_nominal(c, config.nominal_std, config.test_draws, scenarios, config, g)
        for c in scenarios.nominal_centres
    ]
    nominal.append(draw_nominal(scenarios.pool_b_nominal_centre, config.pool_b_nominal_std,
                                config.test_draws, scenarios, config, g))
    return {"critical": critical, "nominal": nominal}


def _evaluate(model: nn.Module, tests: dict[str, Any], unseen: list[int]) -> dict[str, Any]:
    per_region = [_accuracy(model, x, y) for x, y in tests["critical"]]
    nominal_x = torch.cat([x for x, _ in tests["nominal"]])
    nominal_y = torch.cat([y for _, y in tests["nominal"]])
    return {
        "unseen_critical_acc": float(np.mean([per_region[j] for j in unseen])),
        "critical_acc": float(np.mean(per_region)),
        "nominal_acc": _accuracy(model, nominal_x, nominal_y),
        "per_region_acc": per_region,
    }


def train_classifier(
    pool: Pool, config: DensityConfig, seed: int, tests: dict[str, Any], unseen: list[int]
) -> tuple[nn.Module, list[float]]:
    """Full-batch AdamW with BCE; returns the model and its unseen-critical learning curve."""
    torch.manual_seed(seed)
    model = make_classifier(config.hidden)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    loss_fn = nn.BCEWithLogitsLoss()
    g = torch.Generator().manual_seed(seed)
    curve: list[float] = []
    for epoch in range(config.epochs):
        model.train()
        order = torch.randperm(len(pool.y), generator=g)  # reshuffled each epoch (full batch)
        loss = loss_fn(model(pool.x[order]).squeeze(-1), pool.y[order])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if (epoch + 1) % config.eval_every == 0 or epoch + 1 == config.epochs:
            per_region = [_accuracy(model, *tests["critical"][j]) for j in unseen]
            curve.append(float(np.mean(per_region)))
    model.eval()
    return model, curve


def _paired_test(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """Paired t-test of B vs A across seeds and Cohen's d of the differences ``d = mean/sd``."""
    diff = b - a
    mean, sd = float(diff.mean()), float(diff.std(ddof=1))
    if sd > 0:
        res = stats.ttest_rel(b, a)
        p_value, t_stat, cohens_d = float(res.pvalue), float(res.statistic), mean / sd
    else:  # identical differences on every seed: the t statistic is undefined
        p_value, t_stat, cohens_d = (1.0 if mean == 0 else 0.0), None, None
    return {
        "p_value": p_value,
        "t_statistic": t_stat,
        "cohens_d": cohens_d,
        "mean_difference_b_minus_a": mean,
        "b_better_on_every_seed": bool((diff > 0).all()),
        "b_better_or_equal_on_every_seed": bool((diff >= 0).all()),
    }


@torch.no_grad()
def _probability_map(model: nn.Module, config: DensityConfig) -> np.ndarray:
    xs = torch.linspace(-4, 4, config.grid_size)
    ys = torch.linspace(-5.5, 5.5, config.grid_size)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(-1, 2)
    return torch.sigmoid(model(grid)).reshape(config.grid_size, config.grid_size).numpy()


METRICS = ("unseen_critical_acc", "critical_acc", "nominal_acc")


def run_experiment(config: DensityConfig, output_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Run all seeds for both pools, write ``results.json``, ``report.md`` and the figures.

    Args:
        config: the experiment settings.
        output_dir: the run directory (created).
        progress: show a tqdm bar over seeds.

    Returns:
        The content of ``results.json``.
    """
    from torchrl_crit.toy import information_density_plots as plots

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    unseen = [j for j in range(config.num_critical) if j != config.pool_a_critical]
    per_seed: dict[str, list[dict[str, Any]]] = {"pool_a": [], "pool_b": []}
    curves: dict[str, list[list[float]]] = {"pool_a": [], "pool_b": []}
    maps: dict[str, list[np.ndarray]] = {"pool_a": [], "pool_b": []}
    first_pools: tuple[Pool, Pool] | None = None
    for i in tqdm(range(config.seeds), desc="seeds", disable=not progress):
        seed = config.base_seed + i
        pools = build_pools(config, seed)
        first_pools = first_pools or pools
        tests = _test_sets(config, seed)
        for name, pool in zip(("pool_a", "pool_b"), pools, strict=True):
            model, curve = train_classifier(pool, config, seed, tests, unseen)
            per_seed[name].append({"seed": seed, **_evaluate(model, tests, unseen)})
            curves[name].append(curve)
            maps[name].append(_probability_map(model, config))

    results: dict[str, Any] = {"seeds": config.seeds, "epochs": config.epochs}
    for name in ("pool_a", "pool_b"):
        rows = per_seed[name]
        summary = {
            m: {"mean": float(np.mean([r[m] for r in rows])), "std": float(np.std([r[m] for r in rows], ddof=1))}
            for m in METRICS
        }
        regions = np.array([r["per_region_acc"] for r in rows])
        summary["per_region_acc"] = {"mean": regions.mean(0).tolist(), "std": regions.std(0, ddof=1).tolist()}
        results[name] = summary
    results["tests"] = {
        m: _paired_test(np.array([r[m] for r in per_seed["pool_a"]]), np.array([r[m] for r in per_seed["pool_b"]]))
        for m in METRICS
    }
    results["unseen_regions"] = unseen
    results["pool_a_critical_region"] = config.pool_a_critical
    results["per_seed"] = per_seed
    results["learning_curve"] = {
        "epochs": [e for e in range(1, config.epochs + 1) if e % config.eval_every == 0 or e == config.epochs],
        "pool_a": curves["pool_a"],
        "pool_b": curves["pool_b"],
    }
    results["config"] = json.loads(json.dumps(dataclasses.asdict(config)))

    figures = plots.write_figures(results, maps, first_pools, make_scenarios(config), config, output_dir)
    results["figures"] = [p.name for p in figures]
    atomic_write_json(output_dir / "results.json", results)
    atomic_write_text(output_dir / "report.md", _report(results))
    return results


def _report(results: dict[str, Any]) -> str:
    names = {"unseen_critical_acc": "unseen-critical accuracy (primary)", "critical_acc": "critical accuracy",
             "nominal_acc": "nominal accuracy"}
    lines = [
        "# Information density: Pool A (1 critical x 10) vs Pool B (10 critical x 1)",
        "",
        f"{results['seeds']} seeds, {results['epochs']} epochs of full-batch AdamW; both pools hold 110 "
        "samples at the same critical:nominal ratio (10:100). Paired t-test across seeds; Cohen's d of "
        "the paired differences (B - A).",
        "",
        "| metric | Pool A | Pool B | B - A | p-value | Cohen's d | B better on every seed |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in METRICS:
        a, b, t = results["pool_a"][m], results["pool_b"][m], results["tests"][m]
        lines.append(
            f"| {names[m]} | {a['mean']:.3f} +- {a['std']:.3f} | {b['mean']:.3f} +- {b['std']:.3f} | "
            f"{t['mean_difference_b_minus_a']:+.3f} | {t['p_value']:.2g} | "
            f"{'n/a' if t['cohens_d'] is None else format(t['cohens_d'], '.2f')} | "
            f"{'yes' if t['b_better_on_every_seed'] else 'no'} |"
        )
    lines += ["", "Per critical region (mean accuracy; * = the region Pool A saw):", "",
              "| region | " + " | ".join(
                  f"{j}{'*' if j == results['pool_a_critical_region'] else ''}"
                  for j in range(len(results['pool_a']['per_region_acc']['mean']))) + " |",
              "|---|" + "---|" * len(results["pool_a"]["per_region_acc"]["mean"])]
    for name in ("pool_a", "pool_b"):
        vals = " | ".join(f"{v:.2f}" for v in results[name]["per_region_acc"]["mean"])
        lines.append(f"| {name} | {vals} |")
    lines += ["", "Figures: " + ", ".join(f"[{f}]({f})" for f in results.get("figures", [])), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Console entry point ``crit-toy-density``."""
    parser = argparse.ArgumentParser(
        prog="crit-toy-density",
        description="Information-density experiment: Pool A (1 critical scenario x 10 draws) vs "
        "Pool B (10 critical scenarios x 1 draw). Defaults reproduce the paper's specification.",
    )
    parser.add_argument("--config", type=Path, help="a YAML recipe (e.g. recipes/toy_density/paper.yaml)")
    parser.add_argument("--seeds", type=int, help="number of seeds (default 10)")
    parser.add_argument("--epochs", type=int, help="training epochs (default 500)")
    parser.add_argument("--output-dir", type=Path, default=Path("runs/toy_density"))
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    overrides: dict[str, Any] = {}
    if args.config is not None:
        from omegaconf import OmegaConf

        overrides.update(OmegaConf.to_container(OmegaConf.load(args.config), resolve=True))
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    known = {f.name for f in dataclasses.fields(DensityConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        parser.error(f"unknown config keys {unknown}; known keys: {sorted(known)}")
    config = DensityConfig(**overrides)
    results = run_experiment(config, args.output_dir, progress=not args.no_progress)
    print(_report(results))
    print(f"run directory: {args.output_dir}")


if __name__ == "__main__":
    main()
