"""The loop's report: a headline, tables in ``report.md`` and four plots, drawn from the run directory only.

The headline and the per-round plot use, per policy, the estimate the report trusts
(:func:`trusted_estimate`): the domain's exact Monte Carlo where the run has it, else the value
evaluator's (``eval.evaluator``) where its weight check passes, else the classifier IS estimate
where its weight check passes, else the Monte Carlo on the shared seeds; a change is computed
between two policies' estimates of the same kind. The headline's last line compares the guided
arm's final round with the control arm's same round, and says whether the CI of the change
excludes 0.

The full table's rows: baseline, each round of the random-collection control and of the
criticality-guided arm, and the routed policy at the chosen tau; columns: IS failure rate with its
95% CI, the uniform (Monte Carlo) estimate on the shared evaluation seeds, the change relative to
the baseline, episodes collected so far, and the paired F->S / S->F counts against the baseline.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_crit.core.estimate import FailureRateEstimate, paired_outcomes, rate_ratio_interval
from torchrl_crit.core.io import atomic_path, atomic_write_text
from torchrl_crit.evolve.rundir import RunDir

__all__ = ["ESTIMATE_SOURCES", "MIN_ESS", "PLOTS", "report_rows", "trusted_estimate", "write_report"]

PLOTS = ("failure_rate_per_round.png", "criticality_pr_reliability.png", "routing_tau.png", "is_vs_mc.png")


def report_rows(run: RunDir) -> list[dict[str, Any]]:
    """The table's rows, from ``metrics.jsonl``."""
    done = {r["unit"]: r for r in run.metrics()}
    base_rate = done["baseline_eval"]["is"]["rate"]
    rows = [{"name": "baseline", "unit": "baseline_eval", "episodes": done["round0_collect"]["episodes"]}]
    for arm, label in (("control", "random control"), ("guided", "criticality-guided")):
        collected = done["round0_collect"]["episodes"]
        rnd = 1
        while f"{arm}_r{rnd}_eval" in done:
            collected += done[f"{arm}_r{rnd}_collect"]["episodes"]
            rows.append({"name": f"{label} r{rnd}", "unit": f"{arm}_r{rnd}_eval", "episodes": collected})
            rnd += 1
    if "routed_eval" in done:
        rows.append({"name": f"routed (tau={done['routing']['tau']:g})", "unit": "routed_eval",
                     "episodes": rows[-1]["episodes"]})
    for row in rows:
        record = done[row["unit"]]
        row["is"], row["mc"] = record["is"], record["mc"]
        row["relative_change"] = (record["is"]["rate"] - base_rate) / base_rate if base_rate > 0 else float("nan")
        row["paired"] = record.get("paired_vs_baseline")
    return rows


def _fmt(est: dict[str, Any]) -> str:
    return f"{est['rate']:.3g} [{est['low']:.3g}, {est['high']:.3g}]"


#: Below this Kish effective sample size an IS estimate rests on a handful of episodes (the report says so).
MIN_ESS = 10.0


def _estimate(record: dict[str, Any]) -> FailureRateEstimate:
    """A metrics record's estimate (its fields; other keys a record may carry are left)."""
    return FailureRateEstimate(**{k: record[k] for k in FailureRateEstimate.__dataclass_fields__ if k in record})


def _weight_cell(est: dict[str, Any]) -> str:
    """``mean W +- se (ESS e of n)`` of an IS estimate, marked where the mean sits > 3 se from 1 or the ESS is
    below :data:`MIN_ESS` (``-``: a record from before the check).
    """
    if "mean_weight" not in est:
        return "-"
    check = _estimate(est)
    flag = f" **off 1 (z {check.mean_weight_z:.1f})**" if check.mean_weight_off_one() else ""
    ess = f"ESS {check.ess:.1f} of {check.n}"
    return f"{check.mean_weight:.3g} +- {check.mean_weight_std_error:.2g}{flag} ({f'**{ess}**' if check.ess < MIN_ESS else ess})"


def _weight_warning(named: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """A paragraph naming the IS estimates whose weights do not average 1 or whose ESS is below
    :data:`MIN_ESS` (none: no lines).
    """
    checked = [(name, _estimate(est)) for name, est in named if "mean_weight" in est]
    off = [name for name, est in checked if est.mean_weight_off_one()]
    few = [name for name, est in checked if est.ess < MIN_ESS and name not in off]
    lines = []
    if off:
        lines += ["", f"**The IS weights of {', '.join(off)} do not average 1** (E_q[W] = 1 under any valid proposal; "
                  "more than 3 standard errors off): the guided episodes have not reached the part of P that holds "
                  "the rest of its mass, so those IS estimates and their CIs are not to be trusted (too low where "
                  "the missing mass fails)."]
    if few:
        lines += ["", f"**The IS estimates of {', '.join(few)} rest on fewer than {MIN_ESS:g} effective episodes** "
                  "(Kish ESS of the weights): one or a few heavy weights carry them, and their CIs cannot show what "
                  "a sample without those episodes would say."]
    if lines:
        lines += ["", "Read the Monte Carlo column there, or evaluate with a proposal whose weights stay bounded: one "
                  "deviation per episode (eval.is_proposal={deviation_steps: <horizon>, guard_threshold: null} for "
                  "these IS episodes, evaluation=one_deviation for the value evaluator where the recipe has it)."]
    return lines


#: The estimates of a policy in the order the headline trusts them, with how the report names each.
ESTIMATE_SOURCES = {
    "exact": "the domain's exact Monte Carlo (shared seeds)",
    "evaluator": "the value evaluator (crit-eval's IS with V)",
    "is": "the classifier IS estimate",
    "mc": "Monte Carlo on the shared evaluation seeds",
}


def _flagged(est: dict[str, Any]) -> bool:
    """Whether the report flags an IS estimate (weights off 1, or an ESS below :data:`MIN_ESS`)."""
    if "mean_weight" not in est:  # a record from before the check: nothing to flag it by
        return False
    check = _estimate(est)
    return check.mean_weight_off_one() or check.ess < MIN_ESS


def _estimates(done: dict[str, Any], unit: str) -> dict[str, dict[str, Any]]:
    """The estimates of ``<policy>_eval`` the report does not flag, by source, in :data:`ESTIMATE_SOURCES` order."""
    record, evaluator = done[unit], done.get(f"{unit.removesuffix('_eval')}_evaluator")
    found = {"exact": record.get("exact"), "evaluator": evaluator["estimate"] if evaluator else None,
             "is": record["is"], "mc": record["mc"]}
    return {source: est for source, est in found.items()
            if est is not None and not (source in ("evaluator", "is") and _flagged(est))}


def trusted_estimate(done: dict[str, Any], unit: str, *others: str) -> tuple[str, dict[str, Any]]:
    """The estimate of ``unit`` the report trusts, and its source (a key of :data:`ESTIMATE_SOURCES`).

    With ``others`` (more ``<policy>_eval`` units), the first source that all have unflagged, so that a
    change between them compares estimates of one kind (the shared-seed MC always qualifies).

    Examples:
        >>> import torch
        >>> from torchrl_crit.core.estimate import failure_rate
        >>> mc = failure_rate(torch.tensor([1.0] + [0.0] * 99)).as_dict()
        >>> few = failure_rate(torch.tensor([1.0] + [0.0] * 7), log_weight=torch.zeros(8)).as_dict()  # ESS 8
        >>> trusted_estimate({"baseline_eval": {"is": few, "mc": mc}}, "baseline_eval")[0]
        'mc'
        >>> many = failure_rate(torch.tensor([1.0] + [0.0] * 99), log_weight=torch.zeros(100)).as_dict()
        >>> trusted_estimate({"baseline_eval": {"is": many, "mc": mc}}, "baseline_eval")[0]
        'is'
    """
    found = [_estimates(done, u) for u in (unit, *others)]
    source = next(s for s in ESTIMATE_SOURCES if all(s in f for f in found))
    return source, found[0][source]


def _change(done: dict[str, Any], unit: str, reference: str) -> tuple[str, str]:
    """``(source, "+x% [lo, hi]")``: ``unit``'s rate relative to ``reference``'s, with the CI of the ratio."""
    source, est = trusted_estimate(done, unit, reference)
    ratio, low, high = rate_ratio_interval(est, _estimates(done, reference)[source])
    if math.isnan(ratio):
        return source, "-"
    return source, f"{ratio - 1:+.0%} [{low - 1:+.0%}, {high - 1:+.0%}]"


def _paired_line(run: RunDir, unit_a: str, unit_b: str, done: dict[str, Any], names: tuple[str, str]) -> str:
    """``unit_a`` vs ``unit_b`` on their shared seeds: F->S / S->F and McNemar's p (exact MC where the run has it)."""
    exact = "exact" in done[unit_a] and "exact" in done[unit_b]
    try:
        a = run.load_tensors(f"{unit_a}_exact" if exact else unit_a)
        b = run.load_tensors(f"{unit_b}_exact" if exact else unit_b)
    except FileNotFoundError:
        return ""
    key = "failed" if exact else "mc_failed"
    n = min(a[key].numel(), b[key].numel())  # episode i is the same episode for both (common random numbers)
    paired = paired_outcomes(a[key][:n], b[key][:n])
    return (f" On {n:,} shared-seed {'exact MC' if exact else 'MC'} episodes: {paired.fail_to_success} fail only "
            f"under {names[0]}, {paired.success_to_fail} only under {names[1]} (McNemar p {paired.p_value:.2g}).")


def _headline_lines(run: RunDir, rows: list[dict[str, Any]], done: dict[str, Any]) -> list[str]:
    """The headline: each policy's trusted estimate and change vs baseline, then guided vs control."""
    lines = ["## Headline", "",
             "Per policy, the estimate this report trusts (exact MC, else the value evaluator, else the classifier IS "
             "estimate, each only where its weight check passes, else Monte Carlo on the shared seeds); a change "
             "compares two estimates of one kind, its CI combining theirs (MOVER; conservative on shared seeds).", "",
             "| policy | failure rate [95% CI] | estimate | change vs baseline [95% CI] |", "|---|---|---|---|"]
    for row in rows:
        source, est = trusted_estimate(done, row["unit"])
        change = "-"
        if row["unit"] != "baseline_eval":
            change_source, change = _change(done, row["unit"], "baseline_eval")
            change += f" ({change_source})" if change_source != source else ""
        lines.append(f"| {row['name']} | {_fmt(est)} | {source} | {change} |")
    guided = max((int(u.split("_r")[1].removesuffix("_eval")) for u in done
                  if u.startswith("guided_r") and u.endswith("_eval")), default=0)
    if guided and f"control_r{guided}_eval" in done:
        unit_g, unit_c = f"guided_r{guided}_eval", f"control_r{guided}_eval"
        source, est_g = trusted_estimate(done, unit_g, unit_c)
        ratio, low, high = rate_ratio_interval(est_g, _estimates(done, unit_c)[source])
        if math.isnan(ratio):
            verdict = "not resolved (no failure in either)"
        elif high < 1:
            verdict = "resolved: guided fails less"
        elif low > 1:
            verdict = "resolved: guided fails more"
        else:
            verdict = "not resolved (the CI of the change includes 0)"
        change = "-" if math.isnan(ratio) else f"{ratio - 1:+.0%} [{low - 1:+.0%}, {high - 1:+.0%}]"
        lines += ["", f"**Guided r{guided} vs control r{guided}: {change} by {ESTIMATE_SOURCES[source]}, "
                  f"{verdict}.**{_paired_line(run, unit_g, unit_c, done, (f'guided r{guided}', f'control r{guided}'))}"]
    return lines + [""]


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight", format="png")


def _yerr(estimates: list[dict[str, Any]]) -> list[list[float]]:
    """Error bars of interval estimates, >= 0 (an interval's bound can sit a rounding error inside the rate)."""
    return [[max(0.0, e["rate"] - e["low"]) for e in estimates], [max(0.0, e["high"] - e["rate"]) for e in estimates]]


def _evaluator_lines(rows: list[dict[str, Any]], done: dict[str, Any]) -> list[str]:
    """The ``evaluator`` units (``eval.evaluator``: ``crit-eval``'s value-criticality IS) beside MC and the truth."""
    def unit(row: dict[str, Any]) -> str:  # baseline_eval -> baseline_evaluator, guided_r1_eval -> guided_r1_evaluator
        return f"{row['unit'].removesuffix('_eval')}_evaluator"

    measured = [row for row in rows if unit(row) in done]
    if not measured:
        return []
    lines = ["", "## Value-criticality evaluator (crit-eval: IS with V, sequential stopping)", "",
             "| policy | IS failure rate [95% CI] | change vs baseline [95% CI] | episodes (+ fitting V) | stopped by | "
             "failures | ESS | mean IS weight (1 if sound; ESS) | MC on shared seeds | exact MC | CI covers exact |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    base = done.get("baseline_evaluator")
    for row in measured:
        ev, record = done[unit(row)], done[row["unit"]]
        exact = record.get("exact")
        change = "-"
        if base is not None and row["unit"] != "baseline_eval":
            # the policy's and the baseline's evaluator episodes are drawn apart (seeds per round): independent
            ratio, low, high = rate_ratio_interval(ev["estimate"], base["estimate"])
            change = "-" if math.isnan(ratio) else f"{ratio - 1:+.0%} [{low - 1:+.0%}, {high - 1:+.0%}]"
        lines.append(
            f"| {row['name']} | {_fmt(ev['estimate'])} | {change} | {ev['episodes']} (+ {ev['fit_episodes']}) | "
            f"{ev['stopped_by']} | {ev['failures']} | {ev['ess']:.1f} | {_weight_cell(ev['estimate'])} | "
            f"{_fmt(record['mc'])} | "
            f"{_fmt(exact) if exact else '-'} | {('yes' if ev['covers_exact'] else 'no') if 'covers_exact' in ev else '-'} |")
    value = {done[unit(row)]["value"] for row in measured}
    lines += _weight_warning([(row["name"], done[unit(row)]["estimate"]) for row in measured])
    lines.append("")
    lines.append(f"V: {', '.join(sorted(value))} (a policy evaluated with another policy's V is still unbiased; "
                 "its fit is charged to the policy it was fitted for). The routed policy is not evaluated this way.")
    lines.append("The change's CI combines the two estimates' own CIs on the log scale (MOVER, "
                 "torchrl_crit.rate_ratio_interval).")
    reference = done["baseline_evaluator"].get("reference") if "baseline_evaluator" in done else None
    searched = done["baseline_evaluator"].get("reference_searched") if "baseline_evaluator" in done else None
    if searched and not reference:
        lines += ["", f"No Monte Carlo reference in {searched} was measured in this run's regime (perturbation, "
                  "terrain, baseline): the baseline's estimate is held to the shared-seed MC only."]
    if reference:
        ev = done["baseline_evaluator"]
        lines += ["", f"Baseline vs the Monte Carlo reference {reference['path']}: IS {_fmt(ev['estimate'])} from "
                  f"{ev['episodes'] + ev['fit_episodes']} episodes (fitting included); reference {_fmt(reference)} "
                  f"from {reference['episodes']} episodes; the IS CI "
                  f"{'covers' if ev['estimate']['low'] <= reference['rate'] <= ev['estimate']['high'] else 'misses'} "
                  "the reference rate."]
    return lines


def _timing_lines(timings: dict[str, float]) -> list[str]:
    """Wall time per kind of unit (``timings.json``); a ``value_*`` fit runs inside the first unit that needs it,
    a ``<arm>_r<r>_start`` estimate inside its round's ``finetune`` (selection) unit.
    """
    if not timings:
        return []
    kinds = {"collect": "collection", "candidate": "finetuning candidates (their selection estimates included)",
             "finetune": "finetuning (with candidates: the selection)", "criticality": "criticality fits",
             "evaluator": "value evaluator (V's fit included)", "eval": "evaluation (IS + shared-seed MC)",
             "mc": "evaluation (IS + shared-seed MC)", "topup": "collection", "routing": "routing sweep"}
    per_kind: dict[str, float] = {}
    for unit, seconds in timings.items():
        if unit.startswith("value_") or unit.endswith("_start"):
            continue  # nested in the evaluator (candidate, selection) unit that first needed it
        kind = next((label for suffix, label in kinds.items() if unit.endswith(suffix) or f"_{suffix}" in unit),
                    "other")
        per_kind[kind] = per_kind.get(kind, 0.0) + seconds
    total = sum(per_kind.values())
    lines = ["", "## Wall time", "", "| units | seconds | share |", "|---|---|---|"]
    lines += [f"| {kind} | {seconds:,.0f} | {seconds / total:.0%} |" for kind, seconds in per_kind.items()]
    lines.append(f"| all (this folder's units; a resumed run counts each unit once) | {total:,.0f} | 100% |")
    return lines


def write_report(run: RunDir) -> Path:
    """Write ``report.md`` and the plots of :data:`PLOTS`; returns the report's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    from sklearn.metrics import precision_recall_curve

    rows = report_rows(run)
    done = {r["unit"]: r for r in run.metrics()}
    lines = ["# Self-evolving finetuning report", "", *_headline_lines(run, rows, done), "## All estimates", ""]
    lines += [
        "Failure rates with 95% CIs: importance-sampled (guided proposal, bootstrap CI) and plain Monte "
        "Carlo on shared uniform evaluation seeds (exact binomial CI). Paired counts are against the "
        "baseline on the same seeds.", "",
        "| policy | IS failure rate [95% CI] | mean IS weight (1 if sound; ESS) | MC failure rate [95% CI] | "
        "change vs baseline | episodes used | F->S | S->F |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        paired = row["paired"] or {}
        change = "-" if row["name"] == "baseline" else f"{100 * row['relative_change']:+.0f}%"
        lines.append(
            f"| {row['name']} | {_fmt(row['is'])} | {_weight_cell(row['is'])} | {_fmt(row['mc'])} | {change} | "
            f"{row['episodes']} | "
            f"{paired.get('fail_to_success', '-') if row['name'] != 'baseline' else '-'} | "
            f"{paired.get('success_to_fail', '-') if row['name'] != 'baseline' else '-'} |"
        )
    lines += _weight_warning([(row["name"], row["is"]) for row in rows])
    tasks = list(done["baseline_eval"].get("mc_per_task", {}))
    if tasks:  # multi-task runs: the shared-seed Monte Carlo rate of each task
        lines += ["", "## Per task (Monte Carlo, shared uniform seeds)", "",
                  "| policy | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
        for row in rows:
            per_task = done[row["unit"]].get("mc_per_task", {})
            lines.append(f"| {row['name']} | " + " | ".join(
                f"{_fmt(per_task[t])} (n={per_task[t]['n']})" if t in per_task else "-" for t in tasks) + " |")
    mc = done["baseline_mc"]["mc"]
    base_is = done["baseline_eval"]["is"]

    def needed(est):
        half = 0.5 * (est["high"] - est["low"])
        return est["n"] * (half / (0.2 * est["rate"])) ** 2 if est["rate"] > 0 else float("inf")

    lines += _evaluator_lines(rows, done)
    lines += [
        "", "## Baseline: importance sampling vs a large Monte Carlo run", "",
        f"- Monte Carlo, {mc['n']} uniform episodes: {_fmt(mc)}; episodes for a 20% relative CI half-width: "
        f"{needed(mc):,.0f}",
        f"- Importance sampling, {base_is['n']} guided episodes: {_fmt(base_is)}; episodes for a 20% relative "
        f"CI half-width: {needed(base_is):,.0f}",
        "", "## Criticality model", "",
        *[f"- {u}: the previous round's model kept ({r['reason']})" if r.get("kept_previous") else
          f"- {u}: val AP {r['val']['average_precision']:.3f}, ROC AUC {r['val']['roc_auc']:.3f}, ECE "
          f"{r['val']['ece']:.3f} ({r['samples']} samples, {r['positives']} positive)"
          for u, r in done.items() if u.endswith("criticality")],
    ]
    lines += _timing_lines(run.timings())
    lines += ["", "Plots: " + ", ".join(f"[{p}](plots/{p})" for p in PLOTS), ""]

    plots = run.path / "plots"
    # 1. failure rate per round, ours vs control
    fig, ax = plt.subplots(figsize=(6, 4))
    sources = set()
    for arm, color in (("guided", "tab:red"), ("control", "tab:blue")):
        units = ["baseline_eval"]
        while f"{arm}_r{len(units)}_eval" in done:
            units.append(f"{arm}_r{len(units)}_eval")
        picked = [trusted_estimate(done, unit, *units) for unit in units]  # one kind along the arm
        sources.update(source for source, _ in picked)
        pts = [est for _, est in picked]
        x = np.arange(len(pts))
        ax.plot(x, [p["rate"] for p in pts], "o-", color=color, label=arm)
        ax.fill_between(x, [p["low"] for p in pts], [p["high"] for p in pts], color=color, alpha=0.2)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))  # rounds are integers
    ax.set_xlabel("round")
    ax.set_ylabel(f"failure rate (95% CI; {', '.join(sorted(sources))})")
    ax.legend()
    _save(fig, plots / PLOTS[0])
    plt.close(fig)
    # 2. PR curve and reliability diagram of the first criticality model
    val = run.load_tensors("criticality_r0_val")
    labels, probs = val["labels"].numpy(), val["probs"].numpy()
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    precision, recall, _ = precision_recall_curve(labels, probs)
    axes[0].plot(recall, precision)
    axes[0].set_xlabel("recall")
    axes[0].set_ylabel("precision")
    axes[0].set_title("criticality r0: PR curve (validation)")
    bins = np.clip((probs * 10).astype(int), 0, 9)
    centres, observed = [], []
    for b in range(10):
        mask = bins == b
        if mask.any():
            centres.append(probs[mask].mean())
            observed.append(labels[mask].mean())
    axes[1].plot([0, 1], [0, 1], "--", color="0.5")
    axes[1].plot(centres, observed, "o-")
    axes[1].set_xlabel("predicted C")
    axes[1].set_ylabel("observed failure share")
    axes[1].set_title("reliability diagram")
    _save(fig, plots / PLOTS[1])
    plt.close(fig)
    # 3. routed failure rate vs tau
    fig, ax = plt.subplots(figsize=(6, 4))
    routing = done["routing"]
    rates = routing["rates"]
    ax.errorbar(routing["taus"], [r["rate"] for r in rates],
                yerr=_yerr(rates), fmt="o-")
    ax.axvline(routing["tau"], color="tab:red", ls="--", label=f"chosen tau = {routing['tau']:g}")
    ax.set_xlabel("tau")
    ax.set_ylabel("routed failure rate (validation, MC)")
    ax.legend()
    _save(fig, plots / PLOTS[2])
    plt.close(fig)
    # 4. IS vs MC estimates per policy
    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(len(rows))
    for k, (key, color) in enumerate((("is", "tab:red"), ("mc", "tab:gray"))):
        vals = [r[key] for r in rows]
        ax.errorbar(x + (k - 0.5) * 0.2, [v["rate"] for v in vals],
                    yerr=_yerr(vals),
                    fmt="o", color=color, label=key.upper())
    ax.set_xticks(x, [r["name"] for r in rows], rotation=30, ha="right")
    ax.set_ylabel("failure rate (95% CI)")
    ax.legend()
    _save(fig, plots / PLOTS[3])
    plt.close(fig)
    return atomic_write_text(run.path / "report.md", "\n".join(lines))
