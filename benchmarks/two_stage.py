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
import math
import time

import torch
from tensordict.nn import TensorDictModule
from torch.utils import benchmark

from torchrl_crit import (
    CellPartition,
    CriticalityMLP,
    FitConfig,
    LastKLabeling,
    PerturbationSpace,
    ProposalConfig,
    TwoStageProposal,
    failure_rate,
    fit_criticality,
    make_criticality_model,
    sample_proposal,
)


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
FORCE_SCALE = 25.0
HORIZON = 50


PROPOSALS = {"maniskill": ProposalConfig.maniskill, "go2": ProposalConfig.go2}


def make_env(space, model, mode, partition, seed, num_envs=8, proposal="maniskill"):
    from torchrl.envs import DoubleToFloat, GymEnv, SerialEnv, StepCounter, TransformedEnv

    from torchrl_crit import ApplyPerturbation, CriticalPerturbation, MujocoBodyForce

    def inner():
        env = TransformedEnv(GymEnv("InvertedPendulum-v5"), DoubleToFloat())
        env.append_transform(StepCounter(max_steps=HORIZON))
        env.append_transform(ApplyPerturbation(MujocoBodyForce("pole", scale=FORCE_SCALE), space))
        return env

    env = TransformedEnv(SerialEnv(num_envs, inner), CriticalPerturbation(
        space, model, mode=mode, partition=partition, seed=seed, proposal=PROPOSALS[proposal]()))
    env.set_seed(seed)
    return env


def pd_policy():
    return TensorDictModule(lambda obs: (obs @ GAINS).clamp(-3, 3).unsqueeze(-1),
                            in_keys=["observation"], out_keys=["action"])


def collect_episodes(env, episodes: int):
    """Roll out until ``episodes`` complete episodes; per episode: failed, log W, steps."""
    from torchrl.collectors import Collector

    frames = episodes * HORIZON
    per_batch = env.batch_size.numel() * HORIZON * 4
    total = per_batch * (2 * frames // per_batch + 1)
    collector = Collector(env, pd_policy(), frames_per_batch=per_batch, total_frames=total)
    out = {"failed": [], "log_w": [], "obs": [], "pert": [], "ep": [], "t": []}
    done_eps, ep_offset = 0, 0
    for batch in collector:
        batch = batch.reshape(-1)
        traj = batch["collector", "traj_ids"]
        for tid in torch.unique(traj):
            sel = batch[traj == tid]
            if not bool(sel["next", "done"][-1]) or bool(sel["step_count"][0] != 0):
                continue  # keep whole episodes only
            out["failed"].append(bool(sel["next", "terminated"].any()))
            out["log_w"].append(float(sel["next", "episode_log_weight"][-1]))
            out["obs"].append(sel["observation"])
            out["pert"].append(sel["perturbation"])
            out["ep"].append(torch.full((len(sel),), ep_offset))
            out["t"].append(torch.arange(len(sel)))
            ep_offset += 1
            done_eps += 1
        if done_eps >= episodes:
            break
    collector.shutdown()
    return out


def variance(episodes: int, proposal: str) -> None:
    space = PerturbationSpace.grid(20, dims=3)
    part = CellPartition.from_grid(space, cells_per_dim=5)
    torch.manual_seed(0)
    start = time.perf_counter()
    # 1. uniform rollouts train the criticality model
    placeholder = CriticalityMLP(4 + 3, (64, 64)).eval()
    train = collect_episodes(make_env(space, placeholder, "uniform", part, seed=1), episodes)
    failed = torch.tensor(train["failed"])
    labels = LastKLabeling(last_k=5, negative_keep=0.2, full_length=None)(
        torch.cat(train["ep"]), torch.cat(train["t"]), failed.long())
    inputs = torch.cat([torch.cat(train["obs"]), torch.cat(train["pert"])], -1)[labels.step_index]
    model = CriticalityMLP(4 + 3, (64, 64))
    fit = fit_criticality(model, inputs, labels.label, config=FitConfig(epochs=60, batch_size=256, progress=False))
    model.eval()
    print(f"\ntraining data: {len(failed)} uniform episodes, {int(failed.sum())} failures; "
          f"criticality val AP {fit.val_metrics['average_precision']:.3f} ({time.perf_counter() - start:.0f} s)")
    # 2. estimates
    rows = []
    for name, mode, partition, seed in (("Monte Carlo (uniform)", "uniform", part, 2),
                                        ("IS single-stage (8,000 scored)", "guided", None, 3),
                                        ("IS two-stage (125 + 64 scored)", "guided", part, 4)):
        t0 = time.perf_counter()
        data = collect_episodes(make_env(space, model, mode, partition, seed, proposal=proposal), episodes)
        wall = time.perf_counter() - t0
        failed = torch.tensor(data["failed"], dtype=torch.float64)
        log_w = None if mode == "uniform" else torch.tensor(data["log_w"], dtype=torch.float64)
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
