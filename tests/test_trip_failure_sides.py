"""studies/evolve_effect/trip_failure_sides.py: failures of each collection by the side of upright, on a written run directory."""

import json
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies" / "evolve_effect"))

import trip_failure_sides as sides  # noqa: E402


def _collection(path: Path, episodes: list[list[tuple[float, float, bool]]]) -> None:
    """Write ``episodes`` (each a list of (theta, streak / trip_steps, terminated) steps) as the loop stores rollouts."""
    rows = [(e, theta, k, done) for e, steps in enumerate(episodes) for theta, k, done in steps]
    n = len(rows)
    td = TensorDict({
        "observation": torch.tensor([[theta, 0.0, k] for _, theta, k, _ in rows]),
        "episode": torch.tensor([e for e, *_ in rows]),
        "next": TensorDict({"terminated": torch.tensor([[done] for *_, done in rows])}, [n]),
    }, [n])
    td.memmap_(path)


def _run(tmp_path: Path, trip_steps: int = 5, observation_dim: int = 3) -> Path:
    run = tmp_path / "run"
    (run / "rollouts").mkdir(parents=True)
    (run / "config.yaml").write_text(f"env:\n  trip_steps: {trip_steps}\n")
    trip_pos, trip_neg, ok = (0.2, 0.8, True), (-0.1, 0.8, True), (0.0, 0.0, False)
    _collection(run / "rollouts" / "round0", [[ok, trip_pos], [ok, ok], [trip_neg]])
    _collection(run / "rollouts" / "guided_r1", [[ok, trip_neg], [trip_neg], [ok, trip_neg], [ok]])
    _collection(run / "rollouts" / "control_r1", [[ok], [ok, ok]])
    _collection(run / "rollouts" / "guided_r10", [[trip_pos]])  # rounds sort as numbers, not as text
    _collection(run / "rollouts" / "guided_r1_eval_uniform", [[trip_pos]])  # an evaluation's rollouts: not counted
    return run


def test_counts_each_collection_by_side_in_round_order(tmp_path):
    rows = sides.failure_sides(_run(tmp_path))
    assert [r["collection"] for r in rows] == ["round0", "guided_r1", "control_r1", "guided_r10"]
    by = {r["collection"]: r for r in rows}
    assert by["round0"] == {"collection": "round0", "episodes": 3, "failures": 2, "theta_positive": 1,
                            "theta_negative": 1, "streak_at_failure": pytest.approx(4.0)}
    assert (by["guided_r1"]["failures"], by["guided_r1"]["theta_positive"], by["guided_r1"]["theta_negative"]) == (3, 0, 3)
    assert by["control_r1"]["failures"] == 0 and by["control_r1"]["streak_at_failure"] is None
    assert by["control_r1"]["episodes"] == 2


def test_cli_prints_the_table_and_writes_json(tmp_path, capsys):
    run = _run(tmp_path)
    out = tmp_path / "sides.json"
    assert sides.main(["--run", str(run), "--out", str(out)]) == 0
    assert "| guided_r1 | 4 | 3 | 0 | 3 | 4.00 |" in capsys.readouterr().out
    assert json.loads(out.read_text())["rows"][0]["collection"] == "round0"
    assert not list(tmp_path.glob("*.tmp*"))


def test_refuses_what_is_not_a_trip_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="rollouts/"):
        sides.failure_sides(tmp_path)
    (tmp_path / "empty" / "rollouts").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no collection"):
        sides.failure_sides(tmp_path / "empty")
    run = tmp_path / "flat"
    (run / "rollouts").mkdir(parents=True)
    (run / "config.yaml").write_text("env:\n  trip_steps: 0\n")
    td = TensorDict({"observation": torch.zeros(2, 2), "episode": torch.zeros(2, dtype=torch.long),
                     "next": TensorDict({"terminated": torch.zeros(2, 1, dtype=torch.bool)}, [2])}, [2])
    td.memmap_(run / "rollouts" / "round0")
    with pytest.raises(ValueError, match="not an env=trip run"):
        sides.failure_sides(run)
