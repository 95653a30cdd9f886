r"""``crit-libero``: the paper's LIBERO procedure end to end in the real simulator.

Stages (each writes under ``output_dir`` and is skipped when its output exists, so a stopped run
resumes; rollouts resume per batch):

1. ``make_pools``: ~1,000 initial states per task by seeding, audited disjoint from the official
   50 (:mod:`lerobot_ext.libero.pool`); a share is held out as the validation pool.
2. ``make_demonstrations``: the demonstration dataset (an existing LIBERO-format LeRobotDataset
   with ``observation.initial_state``, or recorded with the scripted expert from other seeds).
3. ``make_base_policy``: a LeRobot policy folder, or ``lerobot-train`` on all demonstrations (the
   paper's warm-up BC round).
4. ``make_rollouts`` of the base policy from the pool (criticality data and validation).
5. ``make_criticality``: the ``libero`` preset on ``(s0, failed)``, inputs right-padded.
6. ``make_selections``: every demo's ``s0`` scored; draws by ``q(i)`` stratified per task, and
   the random arm (same number, uniform without replacement); curated datasets written.
7. ``make_finetuned``: ``lerobot-crit-train`` from the base policy, once per arm.
8. ``make_routing``: base and finetuned on the validation pool; ``tau`` per suite by sweep.
9. ``make_evaluation``: base / random / finetune-only / routed on the official states; the
   per-suite table (``report.md``, ``report.json``, ``report.png``).

Run ``crit-libero --config_path=recipes/libero/tiny.yaml`` (draccus; any field can be
overridden, e.g. ``--pool.num_states=1000``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_crit.core.io import atomic_path, atomic_write_json, atomic_write_text
from torchrl_crit.core.routing import DEFAULT_THRESHOLDS

__all__ = ["LiberoRecipeConfig", "main", "run_recipe"]


@dataclass
class PoolConfig:
    """Initial-state pools. Paper: ~1,000 per task."""

    num_states: int = 1000
    first_seed: int = 100_000
    validation_fraction: float = 0.2  # not in the paper: states held out to sweep tau
    tolerance: float = 1e-6


@dataclass
class DemoConfig:
    """The demonstration dataset: ``root`` of an existing one, or recorded by the expert."""

    root: str | None = None
    repo_id: str = "local/libero_demos"
    per_task: int = 50  # LIBERO ships 50 demonstrations per task
    first_seed: int = 500_000
    action_noise: float = 0.3
    cameras: bool = False


@dataclass
class PolicyConfig:
    """The base policy: a ``pretrained_model`` folder, or trained with these lerobot-train flags."""

    path: str | None = None
    train_args: list[str] = field(default_factory=lambda: [
        "--policy.type=smolvla", "--policy.load_vlm_weights=true", "--steps=40000", "--batch_size=32"])


@dataclass
class RolloutConfig:
    """How episodes run."""

    num_envs: int = 8
    cameras: bool = True
    camera_size: int = 128
    episode_length: int | None = None  # lerobot's per-suite limit
    use_async: bool = False


@dataclass
class FinetuneConfig:
    """``lerobot-crit-train`` from the base policy. Paper: 40K steps, AdamW 5e-6, batch 32."""

    num_demos: int = 1000
    epsilon: float = 0.1
    train_args: list[str] = field(default_factory=lambda: [
        "--steps=40000", "--batch_size=32", "--policy.optimizer_lr=5e-6"])


@dataclass
class EvalConfig:
    """Evaluation on the official states. Paper: 50 per task, 3 runs."""

    states_per_task: int = 50
    runs: int = 3
    thresholds: list[float] = field(default_factory=lambda: list(DEFAULT_THRESHOLDS))


@dataclass
class LiberoRecipeConfig:
    """The whole LIBERO recipe; defaults are the paper's scale.

    Args:
        tasks: ``"suite/task_id"`` entries.
        output_dir: where every stage writes.
        pad_to: criticality input width (default: max(92, the largest task state)).
        criticality_epochs: overrides the preset's 200 epochs when set.
        device: where policies train and run.
    """

    tasks: list[str] = field(default_factory=lambda: [f"{s}/{i}" for s in
                                                      ("libero_spatial", "libero_object", "libero_goal", "libero_10")
                                                      for i in range(10)])
    output_dir: str = "outputs/libero"
    pad_to: int | None = None
    criticality_epochs: int | None = None
    device: str = "cpu"  # policies train and run here ("cuda" for a VLA)
    seed: int = 0
    pool: PoolConfig = field(default_factory=PoolConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks is empty; give entries like 'libero_object/0'")
        for entry in self.tasks:
            suite, sep, task = entry.partition("/")
            if not sep or not task.isdigit():
                raise ValueError(f"task entry {entry!r} must look like 'libero_object/0'")
        if not 0.0 < self.pool.validation_fraction < 1.0:
            raise ValueError("pool.validation_fraction must lie in (0, 1)")
        if self.demos.root is None and self.demos.per_task < 1:
            raise ValueError("demos.per_task must be >= 1 when no demos.root is given")

    def task_list(self) -> list[tuple[str, int]]:
        return [(e.partition("/")[0], int(e.partition("/")[2])) for e in self.tasks]


# -- stages -------------------------------------------------------------------------------------
def make_pools(tasks: list[tuple[str, int]], config: PoolConfig, out: Path) -> dict[tuple[str, int], Any]:
    """Generate (or load) and audit one pool per task."""
    from lerobot_ext.libero.pool import InitialStatePool, audit_pool, generate_initial_state_pool

    pools = {}
    for suite, task_id in tasks:
        path = out / "pools" / f"{suite}_{task_id}.npz"
        if path.exists():
            pools[suite, task_id] = InitialStatePool.load(path)
            continue
        pool = generate_initial_state_pool(suite, task_id, config.num_states, first_seed=config.first_seed)
        audit = audit_pool(pool, tolerance=config.tolerance)
        pool.save(path)
        atomic_write_json(out / "pools" / f"{suite}_{task_id}.audit.json", asdict(audit))
        pools[suite, task_id] = pool
    return pools


def make_demonstrations(tasks: list[tuple[str, int]], config: DemoConfig, out: Path, pad_to: int) -> Any:
    """Open the demonstration dataset, or record it with the scripted expert."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ext.libero.demos import ScriptedPickPlace, record_demonstrations
    from lerobot_ext.libero.pool import generate_initial_state_pool

    if config.root is not None:
        return LeRobotDataset(config.repo_id, root=config.root)
    root = out / "demos"
    if root.exists():
        return LeRobotDataset(config.repo_id, root=root)
    episodes = []
    for suite, task_id in tasks:
        pool = generate_initial_state_pool(suite, task_id, config.per_task, first_seed=config.first_seed,
                                           progress=False)
        episodes += [(suite, task_id, s, int(seed)) for s, seed in zip(pool.states, pool.seeds, strict=False)]
    dataset, attempts = record_demonstrations(root, config.repo_id, episodes, pad_to=pad_to, cameras=config.cameras,
                                              expert=ScriptedPickPlace(action_noise=config.action_noise))
    atomic_write_json(out / "demos_attempts.json", attempts, indent=1)
    return dataset


def _train(args: list[str], output_dir: Path, *, device: str) -> Path:
    """Run ``lerobot-crit-train`` in a subprocess (log next to ``output_dir``); return its final model."""
    model = output_dir / "checkpoints" / "last" / "pretrained_model"
    if model.exists():
        return model
    cmd = [sys.executable, "-m", "lerobot_ext.train", *args, f"--output_dir={output_dir}",
           "--policy.push_to_hub=false", "--wandb.enable=false", f"--policy.device={device}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    log = output_dir.with_name(output_dir.name + ".log")
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as handle:  # follow progress with `tail -f`
        returncode = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, text=True, env=env).returncode
    if returncode != 0:
        raise RuntimeError(f"training failed ({' '.join(cmd)}); the end of {log}:\n{log.read_text()[-4000:]}")
    return model


def make_base_policy(config: PolicyConfig, dataset: Any, out: Path, *, device: str) -> Path:
    """The base policy folder (given, or BC on all demonstrations)."""
    if config.path is not None:
        return Path(config.path)
    return _train([f"--dataset.repo_id={dataset.repo_id}", f"--dataset.root={dataset.root}", *config.train_args],
                  out / "train_base", device=device)


def make_runner(policy_path: Path | Any, config: RolloutConfig, records: Path, pad_to: int, *,
                device: str = "cpu") -> Any:
    """A rollout runner for a policy folder (or an already built ``(policy, pre, post)``)."""
    from lerobot_ext.libero.rollout import LiberoRolloutRunner, load_policy_with_processors

    policy = load_policy_with_processors(policy_path, device=device) if isinstance(policy_path, (str, Path)) else policy_path
    return LiberoRolloutRunner(*policy, records_path=records, num_envs=config.num_envs, cameras=config.cameras,
                               camera_size=config.camera_size, episode_length=config.episode_length,
                               pad_to=pad_to, use_async=config.use_async)


def _split_pool(pool: Any, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.random.default_rng(seed).permutation(len(pool))
    n_val = max(1, int(round(fraction * len(pool))))
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def _pool_jobs(pools: dict, split: dict, which: int, source: str) -> list[Any]:
    from lerobot_ext.libero.rollout import RolloutJob

    jobs = []
    for (suite, task_id), pool in pools.items():
        for i in split[suite, task_id][which]:
            jobs.append(RolloutJob(suite, task_id, source, int(i), int(pool.seeds[i]), pool.states[i]))
    return jobs


def _padded(records: list[dict[str, Any]], pad_to: int) -> torch.Tensor:
    from torchrl_crit.core.labels import right_pad

    return torch.cat([right_pad(torch.tensor([r["initial_state"]], dtype=torch.float32), pad_to) for r in records])


def make_criticality(records: list[dict[str, Any]], pad_to: int, epochs: int | None, out: Path, seed: int) -> Any:
    """Fit the ``libero`` preset on ``(s0, failed)`` of the base policy's pool rollouts."""
    from dataclasses import replace

    from torchrl_crit.core.criticality.presets import get_preset, make_criticality_model
    from torchrl_crit.core.fit import fit_criticality, load_criticality, save_criticality

    path = out / "criticality.pt"
    if path.exists():
        return load_criticality(path)[0].eval()
    failed = torch.tensor([0.0 if r["success"] else 1.0 for r in records])
    torch.manual_seed(seed)
    model = make_criticality_model("libero", in_features=pad_to)
    fit = replace(get_preset("libero").fit, seed=seed, **({"epochs": epochs} if epochs else {}))
    result = fit_criticality(model, _padded(records, pad_to), failed, config=fit)
    save_criticality(result.model, path, metadata={"val": {k: float(v) for k, v in result.val_metrics.items()},
                                                   "failure_rate": float(failed.mean()),
                                                   "episodes": len(records)})
    return result.model.eval()


def make_selections(dataset: Any, criticality: Any, config: FinetuneConfig, pad_to: int, out: Path,
                    seed: int) -> dict[str, Any]:
    """Score every demo's ``s0``; write the criticality-selected and the random curated datasets."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ext.hub import write_curated_dataset
    from lerobot_ext.initial_state import extract_initial_states
    from lerobot_ext.selection import SelectionConfig, random_selection, select_demonstrations
    from torchrl_crit.core.proposal import ProposalConfig

    curated = {}
    demos = extract_initial_states(dataset, feature="observation.initial_state", pad_to=pad_to)
    num = min(config.num_demos, len(demos))
    for arm in ("criticality", "random"):
        root = out / f"curated_{arm}"
        repo_id = f"local/libero_{arm}"
        if not root.exists():
            if arm == "criticality":
                with torch.no_grad():
                    score = torch.sigmoid(criticality(demos.states)).reshape(-1)
                selection = select_demonstrations(demos, score, SelectionConfig(
                    num_demos=num, proposal=ProposalConfig(epsilon=config.epsilon), seed=seed), dataset=dataset)
            else:
                selection = random_selection(demos, num, seed=seed, dataset=dataset)
            write_curated_dataset(dataset, selection, root, repo_id=repo_id)
        curated[arm] = LeRobotDataset(repo_id, root=root)
    return curated


def make_finetuned(base: Path, curated: dict[str, Any], config: FinetuneConfig, out: Path, *,
                   device: str) -> dict[str, Path]:
    """``lerobot-crit-train`` from the base policy on each curated dataset (its manifest weights)."""
    return {arm: _train([f"--dataset.repo_id={ds.repo_id}", f"--dataset.root={ds.root}", f"--policy.path={base}",
                         *config.train_args], out / f"train_{arm}", device=device)
            for arm, ds in curated.items()}


def make_routing(base_records: list[dict], fine_records: list[dict], criticality: Any, pad_to: int,
                 thresholds: list[float]) -> dict[str, Any]:
    """``tau`` per suite from base and finetuned outcomes on the validation pool."""
    from lerobot_ext.policies.crit_routed.modeling_crit_routed import tau_per_suite

    with torch.no_grad():
        score = torch.sigmoid(criticality(_padded(base_records, pad_to))).reshape(-1).numpy()
    per_suite: dict[str, dict[str, list]] = {}
    for r, f, c in zip(base_records, fine_records, score, strict=False):
        entry = per_suite.setdefault(r["suite"], {"criticality": [], "base_failed": [], "finetuned_failed": []})
        entry["criticality"].append(float(c))
        entry["base_failed"].append(0 if r["success"] else 1)
        entry["finetuned_failed"].append(0 if f["success"] else 1)
    return tau_per_suite(per_suite, thresholds=thresholds)


def _routed(base: Path, finetuned: Path, criticality: Any, tau: float, pad_to: int, *,
            device: str) -> tuple[Any, Any, Any]:
    from lerobot_ext.libero.rollout import load_policy_with_processors
    from lerobot_ext.policies.crit_routed.modeling_crit_routed import (
        CritRoutedConfig,
        CritRoutedPolicy,
    )

    base_policy, pre, post = load_policy_with_processors(base, device=device)
    fine_policy, _, _ = load_policy_with_processors(finetuned, device=device)
    config = CritRoutedConfig(tau=float(tau), state_feature="observation.initial_state", pad_to=pad_to)
    # both policies share the base's normalisation (finetuning keeps the dataset statistics' format)
    return CritRoutedPolicy(config, base_policy=base_policy, finetuned_policy=fine_policy,
                            criticality=criticality).eval(), pre, post


def make_evaluation(tasks: list[tuple[str, int]], policies: dict[str, Any], config: EvalConfig,
                    rollout: RolloutConfig, pad_to: int, out: Path, *, device: str = "cpu") -> dict[str, Any]:
    """Run every arm on the official states and write the per-suite table."""
    from lerobot_ext.libero.env import official_initial_states
    from lerobot_ext.libero.rollout import jobs_for_states
    from torchrl_crit.core.estimate import failure_rate

    jobs = []
    for suite, task_id in tasks:
        states = official_initial_states(suite, task_id)[: config.states_per_task]
        jobs += jobs_for_states(suite, task_id, states, source="official", repeats=config.runs)
    table: dict[str, dict[str, Any]] = {}
    for arm, policy in policies.items():
        records = make_runner(policy, rollout, out / "rollouts" / f"eval_{arm}.jsonl", pad_to,
                              device=device).run(jobs)
        for suite in dict.fromkeys(s for s, _ in tasks):
            failed = [0 if r["success"] else 1 for r in records if r["suite"] == suite]
            est = failure_rate(failed)
            table.setdefault(suite, {})[arm] = {"failure_rate": est.rate, "low": est.low, "high": est.high,
                                                "episodes": est.n}
    return table


def write_report(table: dict[str, Any], taus: dict[str, float], out: Path, meta: dict[str, Any]) -> Path:
    """``report.md`` / ``report.json`` / ``report.png`` (written through temp files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = ["base", "random", "finetune", "routed"]
    lines = ["# LIBERO: failure rate on the official initial states (95% Clopper-Pearson CI)", "",
             "| suite | tau | " + " | ".join(arms) + " |", "|---|---|" + "---|" * len(arms)]
    for suite, row in table.items():
        cells = [f"{row[a]['failure_rate']:.3f} [{row[a]['low']:.3f}, {row[a]['high']:.3f}] (n={row[a]['episodes']})"
                 for a in arms]
        lines.append(f"| {suite} | {taus[suite]:.2f} | " + " | ".join(cells) + " |")
    lines += ["", "```", json.dumps(meta, indent=1), "```", ""]
    atomic_write_text(out / "report.md", "\n".join(lines))
    atomic_write_json(out / "report.json", {"table": table, "tau": taus, "meta": meta}, indent=1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(table), 3.2))
    width = 0.8 / len(arms)
    for k, arm in enumerate(arms):
        rates = [table[s][arm]["failure_rate"] for s in table]
        err = [[r - table[s][arm]["low"] for s, r in zip(table, rates, strict=False)],
               [table[s][arm]["high"] - r for s, r in zip(table, rates, strict=False)]]
        ax.bar(np.arange(len(table)) + k * width, rates, width, yerr=err, label=arm, capsize=2)
    ax.set_xticks(np.arange(len(table)) + 0.4 - width / 2, list(table))
    ax.set_ylabel("failure rate")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(out / "report.png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return out / "report.md"


def run_recipe(config: LiberoRecipeConfig) -> dict[str, Any]:
    """Run every stage; return ``{"table", "tau", "meta"}``."""
    import time

    from lerobot_ext.libero.env import task_state_dim

    start = time.time()
    out = Path(config.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", asdict(config), indent=1)
    tasks = config.task_list()
    pad_to = config.pad_to or max(92, *(task_state_dim(s, t) for s, t in tasks))
    pools = make_pools(tasks, config.pool, out)
    split = {key: _split_pool(pool, config.pool.validation_fraction, config.seed) for key, pool in pools.items()}
    dataset = make_demonstrations(tasks, config.demos, out, pad_to)
    base = make_base_policy(config.policy, dataset, out, device=config.device)
    base_runner = make_runner(base, config.rollout, out / "rollouts" / "base_pool.jsonl", pad_to, device=config.device)
    train_records = base_runner.run(_pool_jobs(pools, split, 0, "pool"))
    criticality = make_criticality(train_records, pad_to, config.criticality_epochs, out, config.seed)
    curated = make_selections(dataset, criticality, config.finetune, pad_to, out, config.seed)
    finetuned = make_finetuned(base, curated, config.finetune, out, device=config.device)
    val_jobs = _pool_jobs(pools, split, 1, "pool_validation")
    base_val = base_runner.run(val_jobs)
    fine_val = make_runner(finetuned["criticality"], config.rollout, out / "rollouts" / "finetune_validation.jsonl",
                           pad_to, device=config.device).run(val_jobs)
    sweeps = make_routing(base_val, fine_val, criticality, pad_to, config.eval.thresholds)
    taus = {suite: float(s.tau) for suite, s in sweeps.items()}
    table: dict[str, Any] = {}
    for suite, tau in taus.items():
        arms = {"base": base, "random": finetuned["random"], "finetune": finetuned["criticality"],
                "routed": _routed(base, finetuned["criticality"], criticality, tau, pad_to,
                                          device=config.device)}
        suite_tasks = [(s, t) for s, t in tasks if s == suite]
        table.update(make_evaluation(suite_tasks, arms, config.eval, config.rollout, pad_to, out,
                                     device=config.device))
    meta = {"wall_time_s": round(time.time() - start, 1), "pad_to": pad_to, "tasks": config.tasks,
            "pool_states": {f"{s}/{t}": len(p) for (s, t), p in pools.items()},
            "demonstrations": int(dataset.meta.total_episodes),
            "base_pool_failure_rate": float(np.mean([not r["success"] for r in train_records]))}
    write_report(table, taus, out, meta)
    return {"table": table, "tau": taus, "meta": meta}


def main(argv: list[str] | None = None) -> None:
    """Console entry point ``crit-libero``."""
    import draccus

    config = draccus.parse(config_class=LiberoRecipeConfig, args=argv)
    result = run_recipe(config)
    print((Path(config.output_dir) / "report.md").read_text())
    print(f"wall time {result['meta']['wall_time_s']} s")


if __name__ == "__main__":
    main()
