r"""Recorded trial outcomes, checked against their plan, and the importance-sampled failure rate.

An outcomes table has one row per (trial, policy): ``trial_id``, ``outcome`` (``success`` or
``failure``) and, where several policies were tested on the same plan, ``policy``. It comes from a
CSV the operator fills in, or from :func:`record_interactive` (a terminal prompt that saves after
every answer and resumes where it stopped).

:func:`estimate_trials` turns plan + outcomes into, per policy,

.. math:: \hat\mu_{IS} = \frac{1}{n} \sum_i w_i 1_f(i), \qquad w_i = P_i / q_i

with a mid-p gamma CI whose tails are calibrated by simulation under the plan's ``C`` by default
(:func:`torchrl_crit.core.estimate.calibrated_gamma_midp_interval`; with 50-100 trials the percentile
bootstrap under-covers, 0.73-0.87 in studies/trials_coverage/trials_coverage.py, and the uncalibrated mid-p gamma
interval over-covers, 0.98-0.99; a uniform plan, every ``w = 1``: the failure share with its
Clopper-Pearson interval), and for two
policies on the same plan the paired failure->success / success->failure counts with McNemar's
p-value and the routed failure rate per ``tau`` (route to the second policy where ``C >= tau``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from lerobot_ext.trials.plan import TrialPlan
from torchrl_crit.core.io import atomic_write_text

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["OUTCOMES", "estimate_trials", "outcomes_from_flags", "read_outcomes", "record_interactive",
           "write_outcomes"]

#: Accepted outcome values (case-insensitive) and whether each is a failure.
OUTCOMES = {"success": False, "failure": True, "s": False, "f": True}


def _check(table: pd.DataFrame, plan: TrialPlan, source: str) -> pd.DataFrame:
    """Validate an outcomes table against ``plan``; rows are named as in the file (header = row 1)."""
    for column in ("trial_id", "outcome"):
        if column not in table:
            raise ValueError(f"{source}: no {column!r} column (columns: {list(table.columns)})")
    table = table.copy()
    if "policy" not in table:
        table["policy"] = "policy"
    known = set(plan.table["trial_id"].tolist())
    seen: dict[tuple[str, int], int] = {}
    failed = []
    for position, row in enumerate(table.itertuples(index=False)):
        line = position + 2  # the header is line 1
        if row.trial_id is None or (isinstance(row.trial_id, float) and np.isnan(row.trial_id)):
            raise ValueError(f"{source}, row {line}: no trial_id")
        try:
            trial = int(row.trial_id)
            if float(row.trial_id) != trial:  # 1.5 is no trial (int() would read it as 1)
                raise ValueError
        except (TypeError, ValueError):
            raise ValueError(f"{source}, row {line}: trial_id {row.trial_id!r} is not a whole number") from None
        if trial not in known:
            raise ValueError(f"{source}, row {line}: trial {trial} is not in the plan (trials 1..{len(known)})")
        key = (str(row.policy), trial)
        if key in seen:
            raise ValueError(f"{source}, row {line}: trial {trial} of policy {row.policy!r} is already recorded "
                             f"in row {seen[key]}")
        seen[key] = line
        value = "" if row.outcome is None or (isinstance(row.outcome, float) and np.isnan(row.outcome)) \
            else str(row.outcome).strip().lower()
        if value not in OUTCOMES:
            raise ValueError(f"{source}, row {line}: outcome {row.outcome!r} of trial {trial} must be one of "
                             f"{sorted(set(OUTCOMES))} (empty: not recorded)")
        failed.append(OUTCOMES[value])
    table["trial_id"] = table["trial_id"].astype(int)
    table["failed"] = failed
    return table


def read_outcomes(path: str | Path, plan: TrialPlan) -> pd.DataFrame:
    """Read and validate an outcomes CSV (see the module docstring); adds a boolean ``failed`` column.

    Raises:
        ValueError: naming the row: an unknown trial, a trial recorded twice, a missing or unknown outcome.
    """
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no outcomes file {path}")
    return _check(pd.read_csv(path, dtype={"outcome": str, "policy": str}, keep_default_na=False,
                              na_values={"trial_id": [""]}), plan, str(path))


def outcomes_from_flags(plan: TrialPlan, failed: Any, *, policy: str = "policy") -> pd.DataFrame:
    """An outcomes table of ``policy`` from one failure flag per trial of ``plan`` (in trial order)."""
    import pandas as pd

    failed = np.asarray(failed, dtype=bool).reshape(-1)
    if len(failed) != len(plan.table):
        raise ValueError(f"{len(failed)} outcomes for a plan of {len(plan.table)} trials")
    table = pd.DataFrame({"trial_id": plan.table["trial_id"].to_numpy(int), "policy": policy,
                          "outcome": np.where(failed, "failure", "success")})
    return _check(table, plan, f"outcomes of {policy!r}")


def write_outcomes(table: pd.DataFrame, path: str | Path) -> None:
    """The outcomes as CSV (``trial_id``, ``policy``, ``outcome``), written to a temp file and renamed."""
    atomic_write_text(path, table[["trial_id", "policy", "outcome"]].to_csv(index=False))


def record_interactive(plan: TrialPlan, path: str | Path, *, policy: str = "policy",
                       ask: Callable[[str], str] = input, say: Callable[[str], None] = print) -> pd.DataFrame:
    """Ask the operator for each trial's outcome in order, saving after every answer; resumes where it stopped.

    Answers: ``s``/``success``, ``f``/``failure``, ``q`` to stop (what was answered is kept). Trials
    already in ``path`` for this policy are skipped.
    """
    import pandas as pd

    path = Path(path)
    table = (read_outcomes(path, plan)[["trial_id", "policy", "outcome"]] if path.exists()
             else pd.DataFrame({"trial_id": pd.Series(dtype=int), "policy": pd.Series(dtype=str),
                                "outcome": pd.Series(dtype=str)}))
    done = set(table.loc[table["policy"] == policy, "trial_id"].tolist())
    todo = [r for _, r in plan.table.iterrows() if int(r["trial_id"]) not in done]
    say(f"{len(done)} of {len(plan.table)} trials of {policy!r} recorded; {len(todo)} to go ('q' stops)")
    for row in todo:
        trial = int(row["trial_id"])
        where = (f"plate ({row['plate_x']:.3g}, {row['plate_y']:.3g}), banana ({row['banana_x']:.3g}, "
                 f"{row['banana_y']:.3g}) yaw {np.degrees(row['banana_yaw']):.0f} deg")
        while True:
            answer = ask(f"trial {trial}: {where} -> outcome [s/f/q]: ").strip().lower()
            if answer == "q":
                return _check(table, plan, str(path))
            if answer in OUTCOMES:
                break
            say(f"  {answer!r}: answer s (success), f (failure) or q (stop)")
        outcome = "failure" if OUTCOMES[answer] else "success"
        table = pd.concat([table, pd.DataFrame([{"trial_id": trial, "policy": policy, "outcome": outcome}])],
                          ignore_index=True)
        write_outcomes(table, path)
    return _check(table, plan, str(path))


_INTERVALS = ("calibrated", "gamma_midp", "bootstrap")


def estimate_trials(plan: TrialPlan, outcomes: pd.DataFrame, *, confidence: float = 0.95, n_boot: int = 2000,
                    seed: int = 0, thresholds: Any = None,
                    interval: Literal["calibrated", "gamma_midp", "bootstrap"] = "calibrated",
                    simulations: int = 1000, calibrate_min_fit_failures: int = 20) -> dict[str, Any]:
    """The IS failure rate per policy; for two policies also the paired counts and the routing sweep.

    Every policy must have an outcome for every trial of the plan (the estimate needs all ``n``).
    ``interval`` picks a guided plan's CI: ``"calibrated"`` (default: the mid-p gamma interval with its
    tails calibrated by ``simulations`` plans under the plan's own ``C``,
    :func:`~torchrl_crit.core.estimate.calibrated_gamma_midp_interval`; needs the plan's candidates,
    written by ``crit-trials plan``), ``"gamma_midp"`` (uncalibrated; conservative where ``q`` steers to
    the failures) or ``"bootstrap"`` (percentile; under-covers with tens of trials). The coverage of each
    on a simulated operator is in studies/trials_coverage/README.md. The calibrated interval
    trusts ``C``'s shape, so a plan whose ``C`` was fitted on fewer than ``calibrate_min_fit_failures``
    failures (the plan's ``fit_failures``, where known) gets ``"gamma_midp"`` instead (on the simulated
    operator: ``C`` from 6 failures, the calibrated CI covered 0.64, the uncalibrated 0.90; from 24, 0.96),
    as does a policy whose outcomes fail the model check; ``interval_used`` says which.

    Returns:
        ``{"policies": {name: {"rate", "low", "high", "trials", "failures", "ess"}}, "paired": {...},
        "routing": RoutingSweep.as_dict()}`` (the last two with two policies; routing where the plan has ``C``).
    """
    import torch

    from torchrl_crit.core.estimate import (
        calibrated_gamma_midp_interval,
        failure_rate,
        paired_outcomes,
    )
    from torchrl_crit.core.routing import sweep_routing_threshold
    from torchrl_crit.core.weights import effective_sample_size

    if interval not in _INTERVALS:
        raise ValueError(f"interval={interval!r}: choose one of {_INTERVALS}")
    guided = bool(plan.settings.get("guided", True))
    if guided and interval == "calibrated" and plan.candidate_scores is None:
        raise ValueError("interval='calibrated' simulates plans from the plan's candidates, and this plan has none "
                         "(candidates.npz, written by crit-trials plan since 2026-12-21): draw the plan again, or "
                         "pass interval='gamma_midp' (conservative)")
    fit_failures = plan.settings.get("fit_failures")
    calibrate = guided and interval == "calibrated" and (fit_failures is None
                                                          or fit_failures >= calibrate_min_fit_failures)
    uncalibrated = "bootstrap" if interval == "bootstrap" else "gamma_midp"  # failure_rate's interval (calibrated: the fallback)
    trials = plan.table["trial_id"].to_numpy(int)
    log_weight = torch.as_tensor(plan.log_weight)
    per_policy: dict[str, np.ndarray] = {}
    for name, rows in outcomes.groupby("policy", sort=False):
        by_trial = dict(zip(rows["trial_id"].astype(int), rows["failed"].astype(bool), strict=True))
        missing = [int(t) for t in trials if t not in by_trial]
        if missing:
            raise ValueError(f"policy {name!r} has no outcome for trial(s) {missing[:10]}"
                             f"{' ...' if len(missing) > 10 else ''}: record every trial of the plan first")
        per_policy[str(name)] = np.array([by_trial[int(t)] for t in trials])
    if not per_policy:
        raise ValueError("no outcomes recorded")
    report: dict[str, Any] = {"plan": {k: plan.settings[k] for k in ("num_trials", "num_candidates", "epsilon",
                                                                      "guided", "seed")},
                              "interval": interval if guided else "clopper_pearson", "policies": {}}
    for name, failed in per_policy.items():
        # uniform trials (every w = 1): the failure share with its exact Clopper-Pearson interval
        est = failure_rate(torch.as_tensor(failed), log_weight if guided else None, confidence=confidence,
                           n_boot=n_boot, seed=seed, interval=uncalibrated)
        used = uncalibrated if guided else "clopper_pearson"
        low, high, extra = est.low, est.high, {}
        if calibrate:
            weights = plan.table["w"].to_numpy(float)
            ci = calibrated_gamma_midp_interval(
                weights * failed, weights, candidate_scores=plan.candidate_scores,
                candidate_proposal=plan.candidate_proposal, confidence=confidence, simulations=simulations, seed=seed)
            # calibrated False: the outcomes failed the model check (failures where C does not look), and
            # the interval is the uncalibrated, conservative one
            low, high, extra = ci.low, ci.high, {"model_check_p": ci.model_check_p}
            used = "calibrated" if ci.calibrated else "gamma_midp"
        fail_lw = log_weight[torch.as_tensor(failed)]
        report["policies"][name] = {"rate": est.rate, "low": low, "high": high, "interval_used": used, **extra,
                                    "trials": int(len(failed)),
                                    "failures": int(failed.sum()),
                                    "failure_ess": effective_sample_size(fail_lw) if len(fail_lw) else 0.0}
    if len(per_policy) == 2:
        (base_name, base), (new_name, new) = per_policy.items()
        paired = paired_outcomes(torch.as_tensor(base), torch.as_tensor(new))
        report["paired"] = {"base": base_name, "finetuned": new_name, **paired.as_dict()}
        scores = plan.table["C"].to_numpy(float)
        if np.isfinite(scores).all():
            sweep = sweep_routing_threshold(scores, base, new, plan.log_weight, thresholds=thresholds)
            report["routing"] = sweep.as_dict()
    return report
