"""The information-density experiment: pool composition, outputs, determinism, CLI."""

import json

import pytest
import torch

from torchrl_crit.toy.information_density import (
    DensityConfig,
    build_pools,
    main,
    make_scenarios,
    run_experiment,
)
from torchrl_crit.toy.information_density_plots import FIGURES

TINY = dict(seeds=2, epochs=12, eval_every=4, test_draws=40, grid_size=24)


def test_pools_have_the_specified_composition():
    config = DensityConfig()
    pool_a, pool_b = build_pools(config, seed=0)
    assert len(pool_a.y) == len(pool_b.y) == 110
    assert pool_a.count("critical") == 10 and pool_a.count("nominal") == 100
    assert pool_b.count("critical") == 10 and pool_b.count("nominal") == 100
    # Pool A: 1 critical scenario x 10 draws, 10 nominal scenarios x 10 draws
    assert pool_a.critical_scenarios == {config.pool_a_critical}
    nominal_a = [s for k, s in zip(pool_a.kind, pool_a.scenario) if k == "nominal"]
    assert sorted(set(nominal_a)) == list(range(10)) and all(nominal_a.count(s) == 10 for s in range(10))
    # Pool B: 10 critical scenarios x 1 draw, 1 nominal scenario x 100 draws
    crit_b = [s for k, s in zip(pool_b.kind, pool_b.scenario) if k == "critical"]
    assert sorted(crit_b) == list(range(10))
    assert len({s for k, s in zip(pool_b.kind, pool_b.scenario) if k == "nominal"}) == 1
    # same critical:nominal ratio, and A's critical scenario is one of B's
    assert pool_a.count("critical") / pool_a.count("nominal") == pool_b.count("critical") / pool_b.count("nominal")
    assert pool_a.critical_scenarios <= pool_b.critical_scenarios


def test_labels_follow_the_rule_and_its_exceptions():
    config = DensityConfig()
    scenarios = make_scenarios(config)
    pool_a, pool_b = build_pools(config, seed=3)
    for pool in (pool_a, pool_b):
        crit = torch.tensor([k == "critical" for k in pool.kind])
        nominal_sign = (pool.x[:, 0] > 0).float()
        assert torch.equal(pool.y[~crit], nominal_sign[~crit])  # nominal: sign(x)
        assert (pool.y[crit] != nominal_sign[crit]).all()  # critical: violate sign(x)
        # nominal draws stay out of every exception disc
        dist = torch.cdist(pool.x[~crit], scenarios.critical_centres)
        assert (dist >= config.critical_radius).all()
    labels = scenarios.critical_labels.tolist()
    assert labels == [0.0, 1.0] * 5  # alternating


def test_config_validation():
    with pytest.raises(ValueError, match="ratio"):
        DensityConfig(nominal_draws_b=50)
    with pytest.raises(ValueError, match="seeds"):
        DensityConfig(seeds=1)
    with pytest.raises(ValueError, match="pool_a_critical"):
        DensityConfig(pool_a_critical=10)


def test_tiny_run_writes_valid_results_and_figures(tmp_path):
    results = run_experiment(DensityConfig(**TINY), tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["seeds"] == 2
    for pool in ("pool_a", "pool_b"):
        for metric in ("unseen_critical_acc", "critical_acc", "nominal_acc"):
            stat = on_disk[pool][metric]
            assert 0.0 <= stat["mean"] <= 1.0 and stat["std"] >= 0.0
        assert len(on_disk[pool]["per_region_acc"]["mean"]) == 10
    test = on_disk["tests"]["unseen_critical_acc"]
    assert 0.0 <= test["p_value"] <= 1.0 and "cohens_d" in test
    for name in FIGURES:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    report = (tmp_path / "report.md").read_text()
    assert "unseen-critical accuracy" in report and "| pool_b |" in report
    assert not list(tmp_path.glob(".*.tmp"))
    # the summary equals the per-seed records
    a = [r["unseen_critical_acc"] for r in results["per_seed"]["pool_a"]]
    assert results["pool_a"]["unseen_critical_acc"]["mean"] == pytest.approx(sum(a) / len(a))
    assert len(results["learning_curve"]["pool_a"][0]) == len(results["learning_curve"]["epochs"]) == 3


def test_same_seed_gives_identical_results(tmp_path):
    first = run_experiment(DensityConfig(**TINY), tmp_path / "a", progress=False)
    second = run_experiment(DensityConfig(**TINY), tmp_path / "b", progress=False)
    assert first["per_seed"] == second["per_seed"]
    assert first["learning_curve"] == second["learning_curve"]


def test_cli_reads_recipe_and_overrides(tmp_path, capsys):
    recipe = tmp_path / "r.yaml"
    recipe.write_text("seeds: 5\nepochs: 8\neval_every: 4\ntest_draws: 30\ngrid_size: 20\n")
    main(["--config", str(recipe), "--seeds", "2", "--output-dir", str(tmp_path / "run"), "--no-progress"])
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["seeds"] == 2 and results["epochs"] == 8
    assert "Pool A" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("sedes: 3\n")
    with pytest.raises(SystemExit):
        main(["--config", str(bad), "--output-dir", str(tmp_path / "x")])
