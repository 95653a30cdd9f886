"""The self-evolving effect on the ground-truth pendulum: guided rounds vs the uniform control, measured exactly.

    python studies/evolve_effect/evolve_effect.py --seeds 5 --rounds 3 --seed 0 --out results.json [hydra overrides ...]

For each of ``--seeds`` loop seeds (``--seed``, ``--seed + 1``, ...) it runs ``crit-evolve
--recipe pendulum`` (the loop's own code path: baseline, criticality, guided rounds vs a control
arm collected uniformly with the same budget and settings, finetuning, refit, routing) into
``<out dir>/runs/seed_<s>`` (resumable: a finished unit is not run again), and reads every
policy's **exact** failure rate (``eval.exact_episodes`` episodes of the domain's own Monte
Carlo, common random numbers across the policies of a seed) next to the loop's IS estimate.

``results.json``: per arm (``baseline``, ``guided``, ``control``, ``routed``) a list over rounds of
``{round, rate, low, high, episodes, per_seed}`` (``rate`` the mean over seeds; ``low``/``high`` the
95% Clopper-Pearson interval of the pooled outcomes, which have the mean rate; ``per_seed`` each
seed's ``{rate, low, high}``); rounds start at 0 (the baseline) for guided and control, the routed
policy is the final round's; ``paired`` holds the F->S / S->F counts of each arm's final policy vs
the baseline on shared episodes, and guided vs control, with McNemar's exact p-values
(``mcnemar_p_guided_vs_control``: pooled over seeds); ``evaluator`` (where the recipe's
``eval.evaluator`` is on, the pendulum's default) holds per policy and seed the loop's value-criticality
estimate (``crit-eval``'s: IS with the baseline's ``V``, sequential stopping) with its episodes, fit
episodes and whether its CI covers the exact rate (``covers_exact``: the count over every row). A seed
whose run directory exists is resumed with the dotted overrides given now (``eval.evaluator=true`` adds
the evaluator to finished runs). A table goes to stdout and
``evolve_effect.png`` (round on x, failure rate on a log y axis, one line per arm with its CI band)
beside the json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from torchrl_crit.core.estimate import failure_rate, paired_outcomes
from torchrl_crit.core.io import atomic_write_json
from torchrl_crit.evolve.rundir import RunDir

ARMS = ("guided", "control")


def compose_study_config(seed: int, rounds: int, overrides: list[str]):
    """The pendulum recipe's config for one fresh seed of the study: ``overrides`` on top of the study's own keys."""
    from hydra import compose, initialize_config_dir

    from torchrl_crit.config.recipes import recipe_path

    with initialize_config_dir(config_dir=str(recipe_path("pendulum")), version_base=None):
        # stop_threshold -inf: every round runs (the study compares a fixed number of rounds; -1 still
        # stopped the guided arm where the classifier IS estimate of a round more than doubled)
        return compose(config_name="config", overrides=[f"seed={seed}", f"loop.rounds={rounds}",
                                                       "loop.stop_threshold=-inf", *overrides])


def run_seed(run_dir: Path, seed: int, rounds: int, overrides: list[str], progress: bool) -> RunDir:
    """The loop of one seed (resumed where a run directory holds one)."""
    from omegaconf import OmegaConf

    from torchrl_crit.config.recipes import recipe_path
    from torchrl_crit.evolve.loop import Evolve

    recipe_dir = recipe_path("pendulum")
    if (run_dir / "config.yaml").exists():  # a resumed seed: its config, with the dotted overrides given now
        # (e.g. eval.evaluator=true adds the evaluator units to finished runs; a group choice such as
        # env=rare cannot change a run that has started and is ignored here)
        from hydra.core.override_parser.overrides_parser import OverridesParser

        cfg = OmegaConf.load(run_dir / "config.yaml")
        dotted = [o for o in overrides if "." in o.split("=", 1)[0].lstrip("+")]
        for override in OverridesParser.create().parse_overrides(dotted):  # Hydra's values: -inf is a float
            OmegaConf.update(cfg, override.key_or_group.lstrip("+"), override.value(), merge=True)
    else:
        cfg = compose_study_config(seed, rounds, overrides)
        if int(cfg.eval.get("exact_episodes", 0)) <= 0:
            raise ValueError("the study needs the exact evaluation: eval.exact_episodes must be > 0")
    from torchrl_crit.config.schema import validate_recipe_config

    validate_recipe_config(cfg, recipe_dir)
    Evolve(cfg, run_dir, recipe_dir=recipe_dir, progress=progress).run_all()
    return RunDir(run_dir)


def _interval(outcomes: list[torch.Tensor]) -> dict[str, Any]:
    per_seed = [failure_rate(f).as_dict() for f in outcomes]
    pooled = failure_rate(torch.cat(outcomes))
    return {"rate": sum(p["rate"] for p in per_seed) / len(per_seed), "low": pooled.low, "high": pooled.high,
            "episodes": int(sum(f.numel() for f in outcomes)),
            "per_seed": [{k: p[k] for k in ("rate", "low", "high")} for p in per_seed]}


def _evaluator(run: RunDir, tag: str, unit: str) -> dict[str, Any]:
    """The loop's ``<tag>_evaluator`` (value-criticality IS) of one seed, held to its exact MC."""
    ev, exact = run.metric(f"{tag}_evaluator"), run.metric(unit)["exact"]
    return {**{k: ev["estimate"][k] for k in ("rate", "low", "high")}, "episodes": ev["episodes"],
            "fit_episodes": ev["fit_episodes"], "stopped_by": ev["stopped_by"], "exact": exact["rate"],
            "covers_exact": bool(ev["estimate"]["low"] <= exact["rate"] <= ev["estimate"]["high"])}


def summarise(runs: list[RunDir], rounds: int) -> dict[str, Any]:
    """results.json's content from finished run directories."""
    def exact(run: RunDir, unit: str) -> torch.Tensor:
        return run.load_tensors(f"{unit}_exact")["failed"]

    def loop_is(run: RunDir, unit: str) -> dict[str, float]:
        return {k: run.metric(unit)["is"][k] for k in ("rate", "low", "high")}

    base = [exact(r, "baseline_eval") for r in runs]
    out: dict[str, Any] = {"seeds": len(runs), "rounds": rounds,
                           "baseline": [{"round": 0, **_interval(base)}], "paired": {}}
    for arm in ARMS:
        out[arm] = [{"round": 0, **_interval(base)}]
        for rnd in range(1, rounds + 1):
            out[arm].append({"round": rnd, **_interval([exact(r, f"{arm}_r{rnd}_eval") for r in runs]),
                             "loop_is_per_seed": [loop_is(r, f"{arm}_r{rnd}_eval") for r in runs]})
    if all(r.is_done("baseline_evaluator") for r in runs):  # the value evaluator beside the exact MC
        out["evaluator"] = {"baseline": [_evaluator(r, "baseline", "baseline_eval") for r in runs]}
        for arm in ARMS:
            out["evaluator"][arm] = [[_evaluator(r, f"{arm}_r{rnd}", f"{arm}_r{rnd}_eval") for r in runs]
                                     for rnd in range(1, rounds + 1)]
        rows = [row for rows in (out["evaluator"]["baseline"], *(x for arm in ARMS for x in out["evaluator"][arm]))
                for row in rows]
        out["evaluator"]["covers_exact"] = f"{sum(r['covers_exact'] for r in rows)}/{len(rows)}"
    routed = [exact(r, "routed_eval") for r in runs]
    out["routed"] = [{"round": rounds, **_interval(routed), "tau_per_seed": [r.metric("routing")["tau"] for r in runs]}]
    finals = {arm: [exact(r, f"{arm}_r{rounds}_eval") for r in runs] for arm in ARMS}
    for arm in ARMS:
        out["paired"][f"{arm}_vs_baseline"] = [paired_outcomes(b, f).as_dict() for b, f in zip(base, finals[arm],
                                                                                                  strict=True)]
    out["paired"]["guided_vs_control"] = [paired_outcomes(c, g).as_dict()
                                          for c, g in zip(finals["control"], finals["guided"], strict=True)]
    out["mcnemar_p_guided_vs_control"] = paired_outcomes(torch.cat(finals["control"]),
                                                         torch.cat(finals["guided"])).p_value
    # routed vs the better of base and finetuned on the routed policy's (fewer) shared episodes
    out["routed_vs_better"] = []
    for b, g, rt in zip(base, finals["guided"], routed, strict=True):
        n = rt.numel()
        better = b[:n] if b[:n].float().mean() <= g[:n].float().mean() else g[:n]
        out["routed_vs_better"].append(paired_outcomes(better, rt).as_dict())
    base_rate = out["baseline"][0]["rate"]
    for arm in ARMS:
        out[f"{arm}_reduction"] = 1.0 - out[arm][-1]["rate"] / base_rate if base_rate > 0 else float("nan")
    return out


def table(results: dict[str, Any]) -> str:
    lines = ["| arm | round | failure rate (mean over seeds) | 95% CI (pooled) | per seed |", "|---|---|---|---|---|"]
    for arm in ("baseline", *ARMS, "routed"):
        for row in results[arm]:
            if arm in ARMS and row["round"] == 0:
                continue
            seeds = ", ".join(f"{p['rate']:.2e}" for p in row["per_seed"])
            lines.append(f"| {arm} | {row['round']} | {row['rate']:.3e} | [{row['low']:.3e}, {row['high']:.3e}] | {seeds} |")
    if "evaluator" in results:
        ev = results["evaluator"]
        lines += ["", "| value evaluator (IS, V of the baseline) | round | per seed: IS [95% CI] / exact, episodes (+ fit) |",
                  "|---|---|---|"]
        for arm, per_round in (("baseline", [ev["baseline"]]), *((a, ev[a]) for a in ARMS)):
            for rnd, rows in enumerate(per_round, start=0 if arm == "baseline" else 1):
                cells = "; ".join(f"{r['rate']:.2e} [{r['low']:.2e}, {r['high']:.2e}] / {r['exact']:.2e}"
                                  f"{'' if r['covers_exact'] else ' (misses)'}, {r['episodes']} (+{r['fit_episodes']})"
                                  for r in rows)
                lines.append(f"| {arm} | {rnd} | {cells} |")
        lines.append(f"\nevaluator CIs covering the exact rate: {ev['covers_exact']}")
    lines.append(f"\nguided reduction {results['guided_reduction']:.1%}, control {results['control_reduction']:.1%}; "
                 f"McNemar guided vs control (pooled) p = {results['mcnemar_p_guided_vs_control']:.2e}")
    return "\n".join(lines)


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    colors = {"guided": "tab:red", "control": "tab:blue", "baseline": "black", "routed": "tab:green"}
    for arm in ARMS:
        rows = results[arm]
        x = [r["round"] for r in rows]
        ax.plot(x, [r["rate"] for r in rows], marker="o", color=colors[arm], label=arm)
        ax.fill_between(x, [r["low"] for r in rows], [r["high"] for r in rows], color=colors[arm], alpha=0.2)
    base = results["baseline"][0]
    ax.axhline(base["rate"], color="black", ls="--", lw=1, label="baseline")
    routed = results["routed"][0]
    ax.errorbar([routed["round"] + 0.05], [routed["rate"]],
                yerr=[[routed["rate"] - routed["low"]], [routed["high"] - routed["rate"]]],
                fmt="s", color=colors["routed"], label="routed")
    ax.set_yscale("log")
    ax.set_xticks(range(results["rounds"] + 1))
    ax.set_xlabel("round")
    ax.set_ylabel("failure rate (exact MC)")
    ax.set_title(f"pendulum, {results['seeds']} seeds")
    ax.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the pendulum recipe")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.rounds < 1:
        parser.error("--seeds and --rounds must be >= 1")
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if any(o.key_or_group.lstrip("+") == "loop.control_arm" and o.value() is False
           for o in OverridesParser.create().parse_overrides(list(args.overrides))):  # Hydra's own parse of the value
        parser.error("loop.control_arm=false: the study compares the guided arm with the control; for guided "
                     "rounds alone run crit-evolve --recipe pendulum loop.control_arm=false ... instead")
    runs = []
    for seed in tqdm(range(args.seed, args.seed + args.seeds), desc="seeds", disable=args.no_progress):
        runs.append(run_seed(args.out.parent / "runs" / f"seed_{seed}", seed, args.rounds, list(args.overrides),
                             progress=not args.no_progress))
    results = {"command": " ".join(sys.argv), "overrides": list(args.overrides), **summarise(runs, args.rounds)}
    atomic_write_json(args.out, results)
    plot(results, args.out.with_name("evolve_effect.png"))
    print(table(results))
    return results


if __name__ == "__main__":
    main()
