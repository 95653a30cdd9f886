r"""``crit-trials``: the real-robot trial tools, one subcommand per step, in order.

- ``features``: the 8-D scene features of the first RGB frame of every episode of a LeRobotDataset
  (``--dataset ROOT --image-key KEY``), or of every PNG/JPEG file of a folder (``--images DIR``), into
  a CSV table (``--out``) with one overlay PNG per frame;
- ``fit``: the ``real_robot`` criticality preset on a features table and a labels CSV (key, outcome);
- ``plan``: 10,000 candidate configurations from a workspace (YAML: the fields of ``Workspace``),
  scored, 100 trials drawn by the eps-mixture (with replacement), ``plan.csv`` + ``plan.json`` + a sheet;
- ``record``: the operator's outcomes, asked trial by trial (saved after every answer, resumable);
- ``estimate``: the IS failure rate per policy, paired counts and the tau sweep for two, as
  ``report.md`` + ``report.json`` (+ ``routing.png``);
- ``curate``: the successful trials' recorded episodes as a curated LeRobotDataset for
  ``lerobot-crit-train`` (failed ones never go to behaviour cloning: they are for ``fit``).

Examples:
    crit-trials features --dataset data/banana --image-key observation.images.front --out features.csv
    crit-trials features --images frames/ --out features.csv --overlays overlays/
    crit-trials fit --features features.csv --labels labels.csv --out crit.pt
    crit-trials plan --model crit.pt --workspace workspace.yaml --out plan/
    crit-trials record --plan plan/ --outcomes outcomes.csv --policy base
    crit-trials estimate --plan plan/ --outcomes outcomes.csv --out report/
    crit-trials curate --dataset data/trials --plan plan/ --outcomes outcomes.csv --episodes episodes.csv \
        --out data/trials_curated --repo-id me/trials_curated
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchrl_crit.core.console import exit_status

__all__ = ["main"]


def _features(args: argparse.Namespace) -> int:
    from lerobot_ext.trials.features import (
        FeatureConfig,
        HSVRange,
        dataset_first_frames,
        features_table,
        folder_frames,
    )

    if args.out.exists() and not args.force:
        raise SystemExit(f"crit-trials features: {args.out} exists; pass --force to replace it")
    overrides = {}
    for name in ("plate", "banana"):
        values = getattr(args, f"{name}_hsv")
        if values is not None:
            try:
                overrides[name] = HSVRange(tuple(values[:3]), tuple(values[3:]))
            except ValueError as err:
                raise SystemExit(f"crit-trials features: --{name}-hsv: {err}") from err
    if args.stem_value_ratio is not None:
        overrides["stem_value_ratio"] = args.stem_value_ratio
    try:
        config = FeatureConfig(**overrides)
    except ValueError as err:
        raise SystemExit(f"crit-trials features: {err}") from None
    if args.images is not None:
        frames = list(folder_frames(args.images))
        if all(isinstance(image, Exception) for _, image in frames):  # a user's folder, not a scene without objects
            raise SystemExit(f"crit-trials features: none of the {len(frames)} image files in {args.images} is a "
                             f"readable image (first: {frames[0][1]}); nothing written")
    else:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if not (args.dataset / "meta" / "info.json").exists():
            raise SystemExit(f"crit-trials features: {args.dataset} is not a LeRobotDataset root (no meta/info.json)")
        dataset = LeRobotDataset(args.repo_id or f"local/{args.dataset.name}", root=args.dataset)
        try:
            frames = list(dataset_first_frames(dataset, args.image_key))
        except KeyError as err:
            raise SystemExit(f"crit-trials features: {err.args[0]}") from err
    overlays = args.overlays if args.overlays is not None else args.out.with_name(args.out.stem + "_overlays")
    table = features_table(frames, config, overlay_dir=None if args.no_overlays else overlays,
                           progress=not args.no_progress)
    from torchrl_crit.core.io import atomic_write_text

    atomic_write_text(args.out, table.to_csv(index=False))
    missing = table[~table["found"]]
    print(f"{len(table)} frames, {len(missing)} with an object not found -> {args.out}")
    for _, row in missing.iterrows():
        print(f"  {row.iloc[0]}: {row['error']}")
    return 0 if len(missing) < len(table) else 1


def _read_csv(path: Path, what: str):
    import pandas as pd

    if not path.exists():
        raise SystemExit(f"crit-trials: no {what} file {path}")
    try:
        return pd.read_csv(path)  # a features table's missing values (objects not found) read back as NaN
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise SystemExit(f"crit-trials: {path} is not a {what} CSV ({type(err).__name__}: "
                         f"{str(err).splitlines()[0][:160]})") from None


def _fit(args: argparse.Namespace) -> int:
    from lerobot_ext.trials.criticality import fit_trial_criticality
    from torchrl_crit.core.fit import save_criticality

    if args.out.exists() and not args.force:
        raise SystemExit(f"crit-trials fit: {args.out} exists; pass --force to replace it")
    features, labels = _read_csv(args.features, "features"), _read_csv(args.labels, "labels")
    features["found"] = features["found"].astype(str).str.lower().isin(["true", "1"])
    try:
        model, metadata = fit_trial_criticality(features, labels, key=args.key, seed=args.seed,
                                                progress=not args.no_progress)
    except ValueError as err:
        raise SystemExit(f"crit-trials fit: {err}") from err
    save_criticality(model, args.out, metadata=metadata)
    print(f"fitted on {metadata['rows']} rows ({metadata['failures']} failures), val AP "
          f"{metadata['val_metrics'].get('average_precision', float('nan')):.3f} -> {args.out}")
    if metadata["left_out_not_found"]:
        print(f"  left out (features not found): {metadata['left_out_not_found']}")
    return 0


def _plan(args: argparse.Namespace) -> int:
    import yaml

    from lerobot_ext.trials.plan import Workspace, draw_plan, write_plan, write_plan_sheet
    from torchrl_crit.core.fit import load_criticality

    if not args.workspace.exists():
        raise SystemExit(f"crit-trials plan: no workspace file {args.workspace}")
    try:
        fields = yaml.safe_load(args.workspace.read_text()) or {}
        if not isinstance(fields, dict):
            raise TypeError(f"it holds a {type(fields).__name__}, not the fields of Workspace")
        workspace = Workspace(**fields)
    except (TypeError, ValueError, yaml.YAMLError) as err:
        raise SystemExit(f"crit-trials plan: {args.workspace}: {str(err).splitlines()[0]} (a YAML mapping of the "
                         "fields of Workspace, e.g. plate_x: [40, 280])") from None
    model, fit_failures = None, None
    if not args.uniform:
        if args.model is None:
            raise SystemExit("crit-trials plan: give --model (a crit-trials fit checkpoint) or --uniform")
        model, metadata = load_criticality(args.model)
        fit_failures = metadata.get("failures")
        if fit_failures is not None and fit_failures < args.min_fit_failures:
            # measured on the simulated operator (studies/trials_coverage/README.md): C fitted on 6 / 24
            # failures made the guided estimate's spread 2.4x / 1.15x uniform trials'; 54 failures: 0.79x
            print(f"crit-trials plan: warning: {args.model} was fitted on {fit_failures} failures (fewer than "
                  f"--min-fit-failures {args.min_fit_failures}); with so few, guided trials can estimate the failure "
                  "rate worse than uniform ones. Label more trials and refit, or plan with --uniform", file=sys.stderr)
    plan = draw_plan(model, workspace, num_trials=args.trials, num_candidates=args.candidates,
                     epsilon=args.epsilon, seed=args.seed, fit_failures=fit_failures)
    try:
        write_plan(plan, args.out, force=args.force)
    except FileExistsError as err:
        raise SystemExit(f"crit-trials plan: {err}") from err
    sheet = write_plan_sheet(plan, args.out / f"sheet.{args.sheet_format}")
    print(f"{args.trials} trials of {args.candidates} candidates -> {args.out / 'plan.csv'}, sheet {sheet}")
    return 0


def _record(args: argparse.Namespace) -> int:
    from lerobot_ext.trials.outcomes import record_interactive
    from lerobot_ext.trials.plan import load_plan

    try:
        plan = load_plan(args.plan)
        record_interactive(plan, args.outcomes, policy=args.policy)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"crit-trials record: {err}") from err
    return 0


#: How report.md names each interval of :func:`~lerobot_ext.trials.outcomes.estimate_trials`.
_INTERVAL_NAMES = {"calibrated": "mid-p gamma, tails calibrated under the plan's C",
                  "gamma_midp": "mid-p gamma (uncalibrated, conservative)", "bootstrap": "percentile bootstrap",
                  "clopper_pearson": "Clopper-Pearson (uniform trials)"}


def _estimate(args: argparse.Namespace) -> int:
    import json

    from lerobot_ext.trials.outcomes import estimate_trials, read_outcomes
    from lerobot_ext.trials.plan import load_plan
    from torchrl_crit.core.io import atomic_path, atomic_write_json, atomic_write_text

    try:
        plan = load_plan(args.plan)
        report = estimate_trials(plan, read_outcomes(args.outcomes, plan), seed=args.seed, interval=args.interval)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"crit-trials estimate: {err}") from err
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "report.json", report)
    lines = [f"# Trial report: {args.plan}", "",
             f"{plan.settings['num_trials']} trials from {plan.settings['num_candidates']} candidates, "
             f"{'guided (eps ' + str(plan.settings['epsilon']) + ')' if plan.settings['guided'] else 'uniform'}; "
             f"CI: {_INTERVAL_NAMES[report['interval']]}.", "",
             "| policy | failures / trials | failure rate [95% CI] | failure ESS |", "|---|---|---|---|"]
    for name, est in report["policies"].items():
        lines.append(f"| {name} | {est['failures']} / {est['trials']} | {est['rate']:.4g} "
                     f"[{est['low']:.4g}, {est['high']:.4g}] | {est['failure_ess']:.1f} |")
    fit_failures = plan.settings.get("fit_failures")
    for name, est in report["policies"].items():
        if report["interval"] != "calibrated" or est["interval_used"] == "calibrated":
            continue
        why = (f"C was fitted on {fit_failures} failures, too few to trust its shape"
               if "model_check_p" not in est else
               f"fewer failures than the estimate implies under C (model check p = {est['model_check_p']:.2g}: "
               "failures where C does not look; refit C on these outcomes before the next plan)")
        lines += ["", f"{name}: the CI is the uncalibrated, conservative one: {why}."]
    if "paired" in report:
        p = report["paired"]
        lines += ["", f"Paired ({p['base']} -> {p['finetuned']}): F->S {p['fail_to_success']}, "
                  f"S->F {p['success_to_fail']}, McNemar p = {p['p_value']:.3g}."]
    if "routing" in report:
        r = report["routing"]
        lines += ["", f"Routing (to {report['paired']['finetuned']} where C >= tau): best tau {r['tau']:.3g}, "
                  f"routed failure rate {r['failure_rate']:.4g} (![sweep](routing.png))."]
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4.5, 3))
        ax.plot(r["thresholds"], r["failure_rates"], marker="o", ms=3)
        ax.axhline(r["base_failure_rate"], ls="--", c="gray", label="base")
        ax.axhline(r["finetuned_failure_rate"], ls=":", c="k", label="finetuned")
        ax.set_xlabel("tau")
        ax.set_ylabel("routed failure rate (IS)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        with atomic_path(args.out / "routing.png") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)
    atomic_write_text(args.out / "report.md", "\n".join(lines) + "\n")
    print("\n".join(lines[4:]))
    print(json.dumps({k: v["rate"] for k, v in report["policies"].items()}), f"-> {args.out}")
    return 0


def _curate(args: argparse.Namespace) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ext.trials.curate import curate_trial_episodes
    from lerobot_ext.trials.outcomes import read_outcomes
    from lerobot_ext.trials.plan import load_plan

    if not (args.dataset / "meta" / "info.json").exists():
        raise SystemExit(f"crit-trials curate: {args.dataset} is not a LeRobotDataset root (no meta/info.json)")
    try:
        plan = load_plan(args.plan)
        outcomes = read_outcomes(args.outcomes, plan)
        dataset = LeRobotDataset(f"local/{args.dataset.name}", root=args.dataset)
        curated, failed = curate_trial_episodes(dataset, plan, outcomes, _read_csv(args.episodes, "episodes"),
                                                args.out, repo_id=args.repo_id, policy=args.policy)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"crit-trials curate: {err}") from err
    print(f"{curated.meta.total_episodes} successful trial episodes -> {args.out} (lerobot-crit-train); "
          f"{len(failed)} failed episodes kept out of BC, for the criticality refit: {failed}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``crit-trials``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="crit-trials", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    feats = sub.add_parser("features", help="scene features of the first frame of every episode (or image file)")
    source = feats.add_mutually_exclusive_group(required=True)
    source.add_argument("--dataset", type=Path, help="LeRobotDataset root")
    source.add_argument("--images", type=Path, help="a folder of PNG/JPEG frames")
    feats.add_argument("--repo-id", default=None, help="the dataset's repo id (default: local/<root name>)")
    feats.add_argument("--image-key", default="observation.images.front", help="the dataset's camera key")
    feats.add_argument("--out", type=Path, required=True, help="the features table (CSV)")
    feats.add_argument("--overlays", type=Path, default=None, help="overlay PNGs (default: <out>_overlays/)")
    feats.add_argument("--no-overlays", action="store_true")
    feats.add_argument("--plate-hsv", type=int, nargs=6, metavar=("H", "S", "V", "H", "S", "V"),
                       help="the plate's HSV box, low then high (default: the paper's 43 28 35 88 185 205)")
    feats.add_argument("--banana-hsv", type=int, nargs=6, metavar=("H", "S", "V", "H", "S", "V"),
                       help="the banana's HSV box (default: 8 65 45 38 255 255)")
    feats.add_argument("--stem-value-ratio", type=float, default=None,
                       help="the stem's dark patch: V at most this share of the banana's median V (default 0.5)")
    feats.add_argument("--force", action="store_true", help="replace an existing --out")
    feats.add_argument("--no-progress", action="store_true")
    fit = sub.add_parser("fit", help="fit the real_robot criticality preset on features + labels")
    fit.add_argument("--features", type=Path, required=True, help="a crit-trials features table")
    fit.add_argument("--labels", type=Path, required=True, help="CSV: the features' key column and outcome")
    fit.add_argument("--key", default=None, help="join column (default: the features table's first)")
    fit.add_argument("--out", type=Path, required=True, help="checkpoint (.pt)")
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--force", action="store_true")
    fit.add_argument("--no-progress", action="store_true")
    plan = sub.add_parser("plan", help="draw a criticality-guided trial plan")
    plan.add_argument("--model", type=Path, default=None, help="a crit-trials fit checkpoint")
    plan.add_argument("--uniform", action="store_true", help="uniform trials (q = P), the Monte Carlo control")
    plan.add_argument("--workspace", type=Path, required=True, help="YAML with the fields of Workspace")
    plan.add_argument("--out", type=Path, required=True, help="folder for plan.csv, plan.json, the sheet")
    plan.add_argument("--trials", type=int, default=100)
    plan.add_argument("--candidates", type=int, default=10_000)
    plan.add_argument("--epsilon", type=float, default=0.1)
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--sheet-format", choices=("png", "pdf"), default="pdf")
    plan.add_argument("--min-fit-failures", type=int, default=50,
                      help="warn when --model was fitted on fewer failures (default 50: below it guided trials were "
                           "no better than uniform ones on the simulated operator)")
    plan.add_argument("--force", action="store_true", help="replace a plan in --out")
    record = sub.add_parser("record", help="enter outcomes trial by trial (saved after each, resumable)")
    record.add_argument("--plan", type=Path, required=True)
    record.add_argument("--outcomes", type=Path, required=True)
    record.add_argument("--policy", default="policy")
    estimate = sub.add_parser("estimate", help="IS failure rate, paired counts and tau sweep")
    estimate.add_argument("--plan", type=Path, required=True)
    estimate.add_argument("--outcomes", type=Path, required=True)
    estimate.add_argument("--out", type=Path, required=True, help="report folder")
    estimate.add_argument("--seed", type=int, default=0, help="seed of the bootstrap or of the calibration's simulations")
    estimate.add_argument("--interval", choices=("calibrated", "gamma_midp", "bootstrap"), default="calibrated",
                          help="CI of a guided plan: mid-p gamma calibrated by simulation under the plan's C (default), "
                               "mid-p gamma uncalibrated (conservative) or percentile bootstrap (under-covers)")
    curate = sub.add_parser("curate", help="the successful trials' episodes as a curated dataset (failures: refit only)")
    curate.add_argument("--dataset", type=Path, required=True, help="the recording (LeRobotDataset root)")
    curate.add_argument("--plan", type=Path, required=True)
    curate.add_argument("--outcomes", type=Path, required=True)
    curate.add_argument("--episodes", type=Path, required=True, help="CSV: trial_id, episode_index [, policy]")
    curate.add_argument("--out", type=Path, required=True, help="root of the curated dataset (new)")
    curate.add_argument("--repo-id", required=True, help="the curated dataset's repo id")
    curate.add_argument("--policy", default=None)
    args = parser.parse_args(argv)
    if args.command == "plan":  # before anything is drawn or written
        if args.trials < 1 or args.candidates < 1:
            parser.error(f"plan: --trials ({args.trials}) and --candidates ({args.candidates}) must be >= 1")
        if not 0.0 < args.epsilon <= 1.0:  # nan fails this too
            parser.error(f"plan: --epsilon {args.epsilon} must lie in (0, 1] (the uniform share of q; 1: uniform)")
    commands = {"features": _features, "fit": _fit, "plan": _plan, "record": _record, "estimate": _estimate,
                "curate": _curate}
    if args.command not in commands:
        raise AssertionError(args.command)  # argparse rejects other commands
    try:
        return commands[args.command](args)
    except SystemExit as stop:
        return exit_status(stop)
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as err:  # a path of the user's
        print(f"crit-trials {args.command}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # every file is written atomically; record saves after each trial
        print(f"crit-trials {args.command}: interrupted"
              + ("; the outcomes entered so far are saved: run record again to go on" if args.command == "record"
                 else "; nothing half-written"), file=sys.stderr)
        return 130
    except EOFError:  # record's input ended (a closed terminal or pipe)
        print(f"crit-trials {args.command}: the input ended; the outcomes entered so far are saved: run record "
              "again to go on", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
