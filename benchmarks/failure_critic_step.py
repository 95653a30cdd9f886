"""Seconds per gradient step of the failure critic (loss=failure_critic_bc): the exact sum over every candidate vs sampled draws.

    python benchmarks/failure_critic_step.py --recipe go2 --samples 16 64 256 --steps 5 [hydra overrides ...]

Builds the recipe's domain and the loop's own objective (``make_loss`` on the ``loss`` group, the
critic's ``qvalue_hidden`` MLP, the domain's actor) over a synthetic batch of the domain's shapes
(observations and critic states ~ N(0, 1), perturbations drawn from the candidates, actions
uniform in the bounds), and times one optimiser step (critic loss + policy loss, backward, Adam)
per variant, the variants alternating step by step (timings drift between runs on this machine).
The exact sum runs ``--exact-steps`` steps (Go2's 10^4 bumps: tens of seconds each). Prints a
table and writes ``--out`` (json) if given.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json


def _batch(domain, size: int, generator: torch.Generator) -> TensorDict:
    """A batch of the loss's keys with the domain's shapes (values random: the cost does not depend on them)."""
    def states(key: str) -> torch.Tensor:
        dim = domain.observation_dim if key == "observation" else domain.criticality_input_dim - domain.space.dim
        return torch.randn(size, dim, generator=generator)

    low, high = domain.action_low, domain.action_high
    index = torch.randint(domain.space.num_candidates, (size,), generator=generator)
    done = torch.rand(size, 1, generator=generator) < 0.05
    data = {"observation": states("observation"), ("next", "observation"): states("observation"),
            "perturbation": domain.space.candidates[index].float(),
            "action": low + (high - low) * torch.rand(size, low.numel(), generator=generator),
            ("next", "terminated"): done & (torch.rand(size, 1, generator=generator) < 0.5), ("next", "done"): done}
    for key in domain.crit_state_keys:
        if key != "observation":
            data[key], data["next", key] = states(key), states(key)
    return TensorDict(data, [size])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="go2")
    parser.add_argument("--samples", type=int, nargs="+", default=[16, 64, 256], help="candidate_samples variants")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per sampled variant")
    parser.add_argument("--exact-steps", type=int, default=2, help="timed steps of the exact sum (0: skip it)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the optim group's batch_size")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("overrides", nargs="*", help="hydra overrides of the recipe (e.g. perturbation=rare)")
    args = parser.parse_args(argv)

    from hydra import compose, initialize_config_dir

    from torchrl_crit.config.recipes import recipe_path
    from torchrl_crit.config.registry import make_domain
    from torchrl_crit.evolve.builders import make_loss

    with initialize_config_dir(config_dir=str(recipe_path(args.recipe)), version_base=None):
        cfg = compose(config_name="config", overrides=["loss=failure_critic_bc", "optim=critic", *args.overrides])
    domain = make_domain(cfg.env, cfg.perturbation, cfg.criticality)
    batch_size = int(args.batch_size or cfg.optim.batch_size)
    generator = torch.Generator().manual_seed(0)
    data = _batch(domain, 4 * batch_size, generator)
    actor = domain.make_actor(tuple(cfg.env.actor_hidden)) if "actor_hidden" in cfg.env else domain.make_actor()
    variants = ([None] if args.exact_steps > 0 else []) + list(args.samples)
    setups = {}
    for samples in variants:
        loss_cfg = OmegaConf.merge(cfg.loss, {"candidate_samples": samples})
        setup = make_loss(loss_cfg, actor, domain.make_value(), domain, data, actor,
                          episode_id=torch.arange(data.numel()))
        setups[samples] = (setup.loss, setup.data, torch.optim.Adam(setup.loss.parameters(), lr=1e-4))
    seconds: dict = {samples: [] for samples in variants}
    rounds = max(args.steps, args.exact_steps)
    for step in tqdm(range(rounds + 1), desc="steps"):  # step 0 warms every variant up, untimed
        for samples, (loss_fn, batch_data, optimizer) in setups.items():
            if step > (args.exact_steps if samples is None else args.steps):
                continue
            batch = batch_data[torch.randint(batch_data.numel(), (batch_size,), generator=generator)]
            started = time.perf_counter()
            out = loss_fn(batch)
            optimizer.zero_grad()
            (out["loss_qvalue"] + out["loss_policy"]).backward()
            optimizer.step()
            if step:
                seconds[samples].append(time.perf_counter() - started)
    rows = [{"candidate_samples": samples, "candidates_per_state": domain.space.num_candidates if samples is None else samples,
             "seconds_per_step": statistics.median(values), "steps": len(values)} for samples, values in seconds.items()]
    print(f"recipe {args.recipe} {' '.join(args.overrides)}: {domain.space.num_candidates} candidates, batch {batch_size}")
    print("| candidate_samples | critic evaluations per state | s per step (median) | steps |\n|---|---|---|---|")
    for row in rows:
        print(f"| {row['candidate_samples'] or 'exact'} | {row['candidates_per_state']} | {row['seconds_per_step']:.3g} | "
              f"{row['steps']} |")
    if args.out is not None:
        atomic_write_json(args.out, {"recipe": args.recipe, "overrides": args.overrides, "batch_size": batch_size,
                                     "rows": rows})


if __name__ == "__main__":
    main()
