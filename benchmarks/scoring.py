"""Candidate scoring throughput: naive concatenation vs factored first layer, vs torch GEMM.

For the Go2 preset (10,000 terrain candidates, 52-D state) and the ManiSkill preset (1,331
force candidates, 48-D state) this times one decision (score every candidate for one state),
converts it to achieved FLOP/s with the network's multiply-add count, and sets that next to the
rate torch's GEMM reaches on the hidden layer's shape on this CPU.

Usage: python benchmarks/scoring.py [--min-run-time 3.0] [--batch 1] [--json]
"""

from __future__ import annotations

import argparse
import json

import torch
from torch import nn
from torch.utils import benchmark

from torchrl_crit import CandidateScorer, get_preset


def linear_flops(model: nn.Module, rows: int, skip_first: bool = False) -> float:
    linears = [m for m in model.modules() if isinstance(m, nn.Linear)]
    if skip_first:
        linears = linears[1:]
    return float(sum(2 * rows * m.in_features * m.out_features for m in linears))


def time_interleaved(stmts: dict[str, str], env: dict, min_run_time: float, rounds: int = 7) -> dict:
    """Median seconds per call of each statement, measured in alternating rounds.

    Alternating the statements round by round spreads any drift of the machine (frequency,
    the other core's load) over all of them, so their ratios are fair.
    """
    timers = {k: benchmark.Timer(stmt=v, globals=env, num_threads=torch.get_num_threads())
              for k, v in stmts.items()}
    number = {k: max(1, int(min_run_time / rounds / max(t.timeit(3).median, 1e-6)))
              for k, t in timers.items()}
    samples: dict[str, list[float]] = {k: [] for k in stmts}
    for _ in range(rounds):
        for k, t in timers.items():
            samples[k].append(t.timeit(number[k]).median)
    return {k: sorted(v)[len(v) // 2] for k, v in samples.items()}


def bench_preset(name: str, num_candidates: int, batch: int, min_run_time: float) -> dict:
    torch.manual_seed(0)
    preset = get_preset(name)
    model = preset.build().eval()
    candidates = torch.rand(num_candidates, preset.perturbation_dim) * 2 - 1
    states = torch.randn(batch, preset.state_dim)
    naive = CandidateScorer(model, candidates, factored=False)
    factored = CandidateScorer(model, candidates, factored=True)
    rows = batch * num_candidates
    first = model.first_linear
    flops_naive = linear_flops(model, rows)
    # factored: state part once per state, candidate projection cached, rest per candidate
    flops_factored = 2 * batch * preset.state_dim * first.out_features + linear_flops(model, rows, skip_first=True)
    hidden = [m for m in model.modules() if isinstance(m, nn.Linear)][1]
    a = torch.randn(rows, hidden.in_features)
    w = torch.randn(hidden.out_features, hidden.in_features)
    bias = torch.randn(hidden.out_features)
    env = dict(naive=naive, factored=factored, states=states, torch=torch, a=a, w=w, bias=bias)
    with torch.no_grad():
        times = time_interleaved(
            {"naive": "naive.logits(states)", "factored": "factored.logits(states)",
             "gemm": "torch.addmm(bias, a, w.T)"},
            env, min_run_time,
        )
    t_naive, t_factored, t_gemm = times["naive"], times["factored"], times["gemm"]
    gemm_rate = 2 * rows * hidden.in_features * hidden.out_features / t_gemm
    return {
        "preset": name,
        "candidates": num_candidates,
        "batch": batch,
        "naive_ms": 1e3 * t_naive,
        "factored_ms": 1e3 * t_factored,
        "naive_candidates_per_s": rows / t_naive,
        "factored_candidates_per_s": rows / t_factored,
        "naive_gflops": flops_naive / t_naive / 1e9,
        "factored_gflops_effective": flops_naive / t_factored / 1e9,
        "factored_gflops_executed": flops_factored / t_factored / 1e9,
        "gemm_gflops": gemm_rate / 1e9,
        "gemm_shape": f"[{rows}x{hidden.in_features}] @ [{hidden.in_features}x{hidden.out_features}]",
        "naive_share_of_gemm": flops_naive / t_naive / gemm_rate,
        "factored_share_of_gemm": flops_factored / t_factored / gemm_rate,
        "speedup_factored_vs_naive": t_naive / t_factored,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--min-run-time", type=float, default=3.0)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args()
    results = [
        bench_preset("go2", 10_000, args.batch, args.min_run_time),
        bench_preset("maniskill", 1_331, args.batch, args.min_run_time),
    ]
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    header = ("preset", "K", "naive ms", "factored ms", "speedup", "naive GF/s", "factored GF/s",
              "GEMM GF/s", "factored/GEMM")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in results:
        print(
            f"| {r['preset']} | {r['candidates']} | {r['naive_ms']:.2f} | {r['factored_ms']:.2f} | "
            f"{r['speedup_factored_vs_naive']:.2f}x | {r['naive_gflops']:.1f} | "
            f"{r['factored_gflops_executed']:.1f} | {r['gemm_gflops']:.1f} | "
            f"{100 * r['factored_share_of_gemm']:.0f}% |"
        )


if __name__ == "__main__":
    main()
