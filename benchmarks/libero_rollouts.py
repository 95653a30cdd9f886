"""LIBERO wall time per rollout episode, with and without cameras, through the rollout runner.

Same task (libero_object/0), same official initial states, same policy (the tiny recipe's
state-based ACT baseline, which ignores images), same fixed episode length (``--steps``: a
policy that does not succeed runs to the limit). Variants: ``CritLiberoEnv(cameras=False)``
(LIBERO's ``ControlEnv``, no renderer) and ``cameras=True`` (two ``--size`` x ``--size`` views,
EGL offscreen, as a VLA needs). Both run ``--envs`` sub-envs in a ``SyncVectorEnv``; env creation
is timed apart. Also timed: the policy alone (``select_action`` incl. pre/post-processing) per
batch.

Usage: MUJOCO_GL=egl python benchmarks/libero_rollouts.py [--steps 100] [--episodes 4] [--envs 2] [--size 128]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    """Time both variants and print a table."""
    import torch

    from lerobot_ext.libero.env import official_initial_states
    from lerobot_ext.libero.rollout import (
        LiberoRolloutRunner,
        jobs_for_states,
        load_policy_with_processors,
    )

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--envs", type=int, default=2)
    parser.add_argument("--size", type=int, default=128)
    args = parser.parse_args()
    torch.set_num_threads(2)
    policy = load_policy_with_processors(REPO / "recipes" / "libero" / "baseline")
    states = official_initial_states("libero_object", 0)[: args.episodes]
    rows = []
    for cameras in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            runner = LiberoRolloutRunner(*policy, records_path=Path(tmp) / "r.jsonl", num_envs=args.envs,
                                         cameras=cameras, camera_size=args.size, episode_length=args.steps,
                                         pad_to=110, progress=False)
            jobs = jobs_for_states("libero_object", 0, states, source="official")
            start = time.perf_counter()
            records = runner.run(jobs)
            wall = time.perf_counter() - start
        steps = sum(r["steps"] for r in records)
        rows.append((cameras, wall, wall / len(records), steps / wall))
    # the policy alone, on a batch of the shape the runner feeds it
    pol, pre, post = policy
    batch = {"observation.state": torch.zeros(args.envs, 8), "observation.environment_state": torch.zeros(args.envs, 6),
             "observation.initial_state": torch.zeros(args.envs, 110), "task": [""] * args.envs}
    pol.reset()
    start = time.perf_counter()
    for _ in range(args.steps):
        post(pol.select_action(pre(dict(batch))))
    per_call = (time.perf_counter() - start) / args.steps
    print(f"libero_object/0, {args.episodes} episodes x {args.steps} steps, {args.envs} sub-envs (SyncVectorEnv)")
    print("| variant | total s (incl. env creation) | s per episode | env steps/s |")
    print("|---|---|---|---|")
    for cameras, wall, per_episode, rate in rows:
        name = f"cameras {args.size}x{args.size} x2" if cameras else "no cameras"
        print(f"| {name} | {wall:.1f} | {per_episode:.1f} | {rate:.1f} |")
    print(f"policy alone (ACT, batch {args.envs}, with processors): {1e3 * per_call:.2f} ms per call")
    print(f"ratio cameras / no cameras per episode: {rows[1][2] / rows[0][2]:.1f}x")


if __name__ == "__main__":
    main()
