"""Which side of upright a pendulum run's trips happen on, per collection: what each round's data can teach.

    python studies/evolve_effect/trip_failure_sides.py --run RUN [--out sides.json]

``env=trip``'s failure mode is symmetric: a push toward either side can hold the motor at its limit
for ``trip_steps`` steps. A finetuned policy can only learn to ease off where its data hold trips, so
this counts, for every collection of a ``crit-evolve --recipe pendulum`` run directory (``round0``,
``guided_r<n>``, ``control_r<n>``), its failing episodes by the sign of ``theta`` on the failing step
and the streak ``k`` there (``k = trip_steps - 1`` for a trip: the state the fix must act in).

A run whose guided collections hold trips on one side only (seed 3 of the ``env=trip`` study:
``theta < 0`` in 980 of 980) cannot fix the other, whatever the critic does there: no failure there,
no gradient there.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from tensordict import TensorDict

from torchrl_crit.core.io import atomic_write_json

COLLECTIONS = re.compile(r"^(round0|(guided|control)_r\d+)$")  # the loop's collections, not its evaluations' rollouts


def failure_sides(run_dir: Path) -> list[dict[str, Any]]:
    """Per collection of ``run_dir``: episodes, failures, failures with ``theta > 0`` / ``< 0`` and their streaks.

    Args:
        run_dir: a ``crit-evolve --recipe pendulum env=trip`` run directory (its ``rollouts/`` folder).

    Returns:
        One row per collection in round order (``round0`` first, then guided before control), each
        ``{collection, episodes, failures, theta_positive, theta_negative, streak_at_failure}``
        (``streak_at_failure``: the mean streak ``k`` on the failing steps, in steps).
    """
    rollouts = Path(run_dir) / "rollouts"
    if not rollouts.is_dir():
        raise FileNotFoundError(f"{rollouts} does not exist: pass --run a crit-evolve run directory (it holds rollouts/)")
    names = [p.name for p in rollouts.iterdir() if COLLECTIONS.match(p.name)]
    if not names:
        raise FileNotFoundError(f"{rollouts} holds no collection (round0, guided_r<n>, control_r<n>)")

    def order(name: str) -> tuple[int, int]:
        return (0, 0) if name == "round0" else (int(name.rsplit("_r", 1)[1]), 0 if name.startswith("guided") else 1)

    trip_steps = _trip_steps(Path(run_dir))  # the third observation is streak / trip_steps
    rows = []
    for name in sorted(names, key=order):
        td = TensorDict.load_memmap(rollouts / name)
        observation = td["observation"]
        if observation.shape[-1] < 3:
            raise ValueError(f"{rollouts / name}: observation has {observation.shape[-1]} dims, not 3 "
                             "(theta, omega, streak / trip_steps): this is not an env=trip run")
        failed = td["next", "terminated"].reshape(-1)
        theta = observation[failed, 0]
        streak = observation[failed, 2] * trip_steps
        rows.append({"collection": name, "episodes": int(td["episode"].unique().numel()), "failures": int(failed.sum()),
                     "theta_positive": int((theta > 0).sum()), "theta_negative": int((theta < 0).sum()),
                     "streak_at_failure": float(streak.mean()) if streak.numel() else None})
    return rows


def _trip_steps(run_dir: Path) -> int:
    from omegaconf import OmegaConf

    config = run_dir / "config.yaml"
    if not config.exists():
        raise FileNotFoundError(f"{config} does not exist: pass --run a crit-evolve run directory")
    trip_steps = int(OmegaConf.load(config).env.get("trip_steps", 0) or 0)
    if trip_steps <= 0:
        raise ValueError(f"{config}: env.trip_steps is {trip_steps}, the motor never trips: this is not an env=trip run "
                         "(crit-evolve --recipe pendulum env=trip)")
    return trip_steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a crit-evolve --recipe pendulum env=trip run directory")
    parser.add_argument("--out", type=Path, default=None, help="write the rows here as JSON")
    args = parser.parse_args(argv)
    rows = failure_sides(args.run)
    print("| collection | episodes | failures | theta > 0 | theta < 0 | mean streak at failure |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        streak = "-" if row["streak_at_failure"] is None else f"{row['streak_at_failure']:.2f}"
        print(f"| {row['collection']} | {row['episodes']} | {row['failures']} | {row['theta_positive']} | "
              f"{row['theta_negative']} | {streak} |")
    if args.out is not None:
        atomic_write_json(args.out, {"run": str(args.run), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
