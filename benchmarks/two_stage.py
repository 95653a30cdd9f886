"""Two-stage proposal: decision cost on the Go2 preset, and IS variance on a MuJoCo push domain.

Part 1 - decision cost: one decision (score, build q, draw) for the Go2 preset over 10,000
terrain candidates (10^4 grid), single-stage vs two-stage with several partitions, timed in
alternating rounds.

Part 2 - estimator variance: InvertedPendulum-v5 under a fixed PD controller, a 3-D push on the
pole every step from a 20^3 force grid (8,000 candidates, 25 N per unit), 50-step episodes
(failure: the pole falls). A criticality model (7 -> 64 -> 64 -> 2) is trained on uniform
rollouts (last-5-steps labels); then the failure rate is estimated by importance sampling with
the per-step ManiSkill proposal (softmax(3C), eps 0.01, gate 0.5, guard 1e-2; ``--proposal go2``
for kappa = C, eps 0.01) with
the single-stage and the two-stage proposal (5^3 cells of 64) and by plain Monte Carlo, and for
each the number of episodes needed for a 20% relative CI half-width is reported.

Usage: python benchmarks/two_stage.py [--part cost|variance|both] [--episodes 600]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import torch
from tensordict.nn import TensorDictModule
from torch.utils import benchmark

from torchrl_crit import (
    CellPartition,
    FitConfig,
    PerturbationSpace,
    ProposalConfig,
    TwoStageProposal,
    failure_rate,
    fit_criticality,
    make_criticality_model,
    sample_proposal,
)
from torchrl_crit.data.rollouts import collect_episodes
from torchrl_crit.domains.gym_force import GymForceConfig, GymForceDomain


# -- part 1 --------------------------------------------------------------------------------
def decision_cost(rounds: int = 7, min_time: float = 2.0) -> None:
    torch.manual_seed(0)
    model = make_criticality_model("go2").eval()
    space = PerturbationSpace.grid(10, dims=4)
    config = ProposalConfig.go2()
    from torchrl_crit import CandidateScorer

    full = CandidateScorer(model, space.candidates)
    state = torch.randn(1, 52)
    g = torch.Generator().manual_seed(0)
    env: dict = {"full": full, "state": state, "config": config, "g": g, "sample_proposal": sample_proposal}
    stmts = {"single-stage (10,000 scored)": "sample_proposal(config.proposal(full(state).double()), generator=g)"}
    for cells in ([5, 5, 2, 2], [5, 5, 5, 5], [2, 2, 2, 2]):
        part = CellPartition.from_grid(space, cells)
        prop = TwoStageProposal(space, part, config)
        rep = CandidateScorer(model, part.representatives_for(space.candidates))
        name = f"two-stage {part.num_cells} cells x {part.cell_size} ({part.num_cells + part.cell_size} scored)"
        env[f"p{len(stmts)}"], env[f"r{len(stmts)}"] = prop, rep
        stmts[name] = f"p{len(stmts)}.draw(r{len(stmts)}, full, state, generator=g)"
    timers = {k: benchmark.Timer(stmt=v, globals=env, num_threads=torch.get_num_threads()) for k, v in stmts.items()}
    with torch.no_grad():
        number = {k: max(1, int(min_time / rounds / max(t.timeit(3).median, 1e-6))) for k, t in timers.items()}
        samples = {k: [] for k in stmts}
        for _ in range(rounds):
            for k, t in timers.items():
                samples[k].append(t.timeit(number[k]).median)
    print(f"\nGo2 preset, 10,000 candidates, one decision, {torch.get_num_threads()} threads")
    print("| proposal | ms per decision | speed-up |")
    print("|---|---|---|")
    base = sorted(samples[next(iter(stmts))])[rounds // 2]
    for k, v in samples.items():
        med = sorted(v)[rounds // 2]
        print(f"| {k} | {1e3 * med:.2f} | {base / med:.1f}x |")


# -- part 2 --------------------------------------------------------------------------------
GAINS = torch.tensor([1.0, 10.0, 1.0, 2.0])  # a = clip(k . obs): a PD balance controller
PROPOSALS = {"maniskill": ProposalConfig.maniskill, "go2": ProposalConfig.go2}


def pd_policy():
    return TensorDictModule(lambda obs: (obs @ GAINS).clamp(-3, 3).unsqueeze(-1),
                            in_keys=["observation"], out_keys=["action"])


def run_episodes(domain, model, mode, proposal, seed, episodes, num_envs=8):
    from torchrl.collectors import Collector

    def factory(total):
        env = domain.make_env(model, mode=mode, proposal=PROPOSALS[proposal](), seed=seed, num_envs=num_envs)
        return Collector(env, pd_policy(), frames_per_batch=num_envs * 200, total_frames=total)

    return collect_episodes(factory, episodes, domain.failed, desc=f"{mode} seed {seed}")


def variance(episodes: int, proposal: str) -> None:
    config = GymForceConfig(force_scale=25.0, points_per_dim=20, horizon=50, last_k=5, negative_keep=0.2)
    single = GymForceDomain(config)
    two_stage = GymForceDomain(dataclasses.replace(config, cells_per_dim=5))
    torch.manual_seed(0)
    start = time.perf_counter()
    # 1. uniform rollouts train the criticality model
    train = run_episodes(two_stage, single.make_criticality_model().eval(), "uniform", proposal, 1, episodes)
    labels = single.labeling(train.steps["episode"], train.steps["step"], train.failed.long())
    inputs = single.criticality_inputs(train.steps)[labels.step_index]
    model = single.make_criticality_model()
    fit = fit_criticality(model, inputs, labels.label, config=FitConfig(epochs=60, batch_size=256, progress=False))
    model.eval()
    print(f"\ntraining data: {len(train)} uniform episodes, {int(train.failed.sum())} failures; "
          f"criticality val AP {fit.val_metrics['average_precision']:.3f} ({time.perf_counter() - start:.0f} s)")
    # 2. estimates
    rows = []
    for name, domain, mode, seed in (("Monte Carlo (uniform)", two_stage, "uniform", 2),
                                     ("IS single-stage (8,000 scored)", single, "guided", 3),
                                     ("IS two-stage (125 + 64 scored)", two_stage, "guided", 4)):
        t0 = time.perf_counter()
        data = run_episodes(domain, model, mode, proposal, seed, episodes)
        wall = time.perf_counter() - t0
        failed = data.failed.double()
        log_w = None if mode == "uniform" else data.log_weight
        est = failure_rate(failed, log_w)
        values = failed if log_w is None else failed * log_w.exp()
        var = float(values.var(correction=1))
        n_needed = 1.96**2 * var / (0.2 * est.rate) ** 2 if est.rate > 0 else math.inf
        rows.append((name, est, var, n_needed, wall, len(failed)))
    print(f"\nInvertedPendulum-v5 push domain, {episodes} episodes per estimator, proposal {proposal}")
    print("| estimator | failure rate [95% CI] | failures seen | ESS | per-episode variance | "
          "episodes for 20% half-width | wall s |")
    print("|---|---|---|---|---|---|---|")
    for name, est, var, n_needed, wall, n in rows:
        print(f"| {name} | {est.rate:.4f} [{est.low:.4f}, {est.high:.4f}] | {est.n_failures}/{n} | "
              f"{est.ess:,.0f} | {var:.2e} | {n_needed:,.0f} | {wall:.0f} |")
    print(f"variance ratio two-stage / single-stage: {rows[2][2] / rows[1][2]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--part", choices=["cost", "variance", "both"], default="both")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--proposal", choices=sorted(PROPOSALS), default="maniskill",
                        help="per-step proposal (maniskill: softmax(3C), gate 0.5, guard 1e-2)")
    args = parser.parse_args()
    if args.part in ("cost", "both"):
        decision_cost()
    if args.part in ("variance", "both"):
        variance(args.episodes, args.proposal)


if __name__ == "__main__":
    main()
