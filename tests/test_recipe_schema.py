"""crit-evolve validates a recipe's settings before it runs or writes anything (#22 item 2)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_crit.config.recipes import recipe_path, shipped_recipes
from torchrl_crit.config.schema import RecipeConfigError, validate_recipe_config


def _options(folder, group):
    shared = folder.parent / "shared" / group
    return sorted({f.stem for base in (folder / group, shared) for f in base.glob("*.yaml")})


@pytest.mark.parametrize("recipe", shipped_recipes())
def test_every_shipped_recipe_and_group_option_validates(recipe):
    folder = recipe_path(recipe)
    with initialize_config_dir(config_dir=str(folder), version_base=None):
        validate_recipe_config(compose(config_name="config"), folder)
        for group in ("loop", "eval", "collector", "optim", "loss", "logger"):
            for option in _options(folder, group):
                validate_recipe_config(compose(config_name="config", overrides=[f"{group}={option}"]), folder)
        for option in _options(folder, "experiment"):  # presets over several groups (Hydra's @package _global_)
            validate_recipe_config(compose(config_name="config", overrides=[f"+experiment={option}"]), folder)


@pytest.mark.parametrize("override, message", [
    ("loop.rounds=-1", "loop.rounds=-1: must be a whole number >= 0"),
    ("loop.rounds=true", "loop.rounds"),
    ("eval.is_episodes=abc", "eval.is_episodes: Value 'abc'"),
    ("+no_such_group=x", "no such group or setting in recipe gym_force"),
    ("+loop.nope=3", "loop.nope"),
    ("no_such.key=1", "do not compose with recipe gym_force"),
    ("loop=nonexistent", "Could not find 'loop/nonexistent'"),
    ("eval.routing_taus=[2.0]", "eval.routing_taus=[2.0]: must be a non-empty list of thresholds in [0, 1]"),
    ("collector.backend=dask", "collector.backend='dask': must be 'local' or 'ray'"),
    ("collector.action_noise=-0.1", "collector.action_noise=-0.1: the std of the additive action noise"),
    ("optim.lr=0", "optim.lr=0"),
    ("perturbation.proposal.epsilon=2.0", "do not make a gym_force domain"),
    ("env.horizon=0", "do not make a gym_force domain"),
    ("loss.beta=0", "loss.beta=0.0: the advantage temperature must be > 0"),
    ("+loss.lambda_typo=1", "loss.lambda_typo"),
    ("loss.type=sac", "loss.type='sac': one of"),
    ("logger.backend=paper", "logger.backend='paper'"),
    ("loop.finetune_candidates=0", "loop.finetune_candidates=0: must be a whole number >= 1"),
    ("loop.finetune_candidates=3", "the candidates are chosen by the value evaluator; set eval.evaluator=true"),
])
def test_bad_settings_stop_before_anything_runs(tmp_path, capsys, override, message):
    from torchrl_crit.evolve.cli import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:  # the console entry point, in process
        main(["--recipe", "gym_force", "--run-dir", str(run_dir), "--no-progress", override])
    err = capsys.readouterr().err
    assert stop.value.code == 2, err[-2000:]
    assert message in err and "Traceback" not in err, err[-2000:]
    assert not run_dir.exists()  # nothing written


@pytest.mark.parametrize("recipe, override, message", [
    ("pendulum", "env.actor_hidden=[]", "baseline.pt is not an actor of this env with env.actor_hidden=[]"),
    ("gym_force", "env.actor_hidden=[8]", "baseline.pt is not an actor of this env with env.actor_hidden=[8]"),
    ("pendulum", "env.baseline=nosuch.pt", "env.baseline=nosuch.pt: no policy checkpoint at"),
    ("pendulum", "env.baseline=train_baseline.py", "is not a torch checkpoint a policy can be read from"),
    ("pendulum", "criticality.hidden=[0]", "criticality.hidden=[0]: layer widths must be whole numbers >= 1"),
    ("go2", "criticality.hidden=[-4]", "criticality.hidden=[-4]: layer widths must be whole numbers >= 1"),
    ("pendulum", "criticality.hidden=[]", "a non-empty list, or null for the domain's preset"),
    ("pendulum", "criticality.fit.class_balanced=maybe", "criticality.fit.class_balanced: Value 'maybe' is not a valid bool"),
    ("pendulum", "criticality.fit.lr=-1", "criticality.fit: lr must be > 0, got -1.0"),
    ("pendulum", "+criticality.fit.typo=1", "criticality.fit.typo: Key 'typo' not in 'FitConfig'"),
    ("pendulum", "+env.no_such=1", "env.no_such: Key 'no_such' not in 'PendulumEnvSchema'"),
    ("pendulum", "+env.push_scal=16", "env.push_scal: Key 'push_scal' not in 'PendulumEnvSchema'"),
    ("go2", "+env.terrain.max_step=30", "env.terrain.max_step: Key 'max_step' not in 'Go2TerrainConfig'"),
    ("go2", "+perturbation.height_rang=[0,1]", "perturbation.height_rang: Key 'height_rang' not in 'Go2PerturbationSchema'"),
    ("gym_force", "+env.horizn=3", "env.horizn: Key 'horizn' not in 'GymForceEnvSchema'"),
    ("gym_force", "+criticality.last=3", "criticality.last: Key 'last' not in 'CriticalitySchema'"),
    ("gym_force", "criticality.negative_keep=0", "negative_keep must lie in (0, 1], got 0.0"),
])
def test_bad_domain_group_settings_stop_before_anything_runs(tmp_path, capsys, recipe, override, message):
    """The env / perturbation / criticality groups are typed per domain (#51): a typo, a wrong type, a bound the
    consumer enforces, a baseline of another layout: exit 2 with the key, no traceback, nothing written."""
    from torchrl_crit.evolve.cli import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", recipe, "--run-dir", str(run_dir), "--no-progress", override])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and "Traceback" not in err, err[-2000:]
    assert "weights_only=False" not in err and "set to `False`" not in err  # no advice to unpickle a stranger's file
    assert not run_dir.exists()


@pytest.mark.parametrize("override, message", [
    ("+evaluation.typo=1", "evaluation.typo: Key 'typo' not in 'EvaluationSchema'"),
    ("evaluation.batch=0", "evaluation.batch=0: must be a whole number >= 1"),
    ("evaluation.rel_half_width=0", "evaluation.rel_half_width=0.0: must be > 0"),
    ("evaluation.min_episodes=200000", "evaluation.min_episodes=200000 exceeds evaluation.max_episodes"),
    ("+evaluation.proposal.defensive_weight=0.99", "defensive_weight must lie in [0, 1 - epsilon]"),
    ("evaluation.proposal.kappa=nope", "evaluation.proposal: kappa must be one of"),
    ("+evaluation.fit.typo=1", "evaluation.fit has unknown keys ['typo']"),
    ("eval.reference=no_such.json", "eval.reference='no_such.json': no file"),
    ("eval.evaluator=false", "eval.reference is shown beside the evaluator's estimate"),
])
def test_bad_evaluator_settings_stop_crit_evolve_and_crit_eval_before_anything_runs(tmp_path, capsys, override,
                                                                                      message):
    """The loop's evaluator units and crit-eval read the evaluation group: both check it first."""
    from torchrl_crit.evaluate.cli import run as eval_main
    from torchrl_crit.evolve.cli import main

    run_dir = tmp_path / "run"
    extra = ["eval.reference=baseline.pt"] if override == "eval.evaluator=false" else []  # a file that exists
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "pendulum", "--run-dir", str(run_dir), "--no-progress", *extra, override])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and "Traceback" not in err, err[-2000:]
    assert not run_dir.exists()  # nothing written
    if override.startswith("evaluation."):
        out = tmp_path / "eval.json"
        with pytest.raises(SystemExit, match=message.replace("[", r"\[").replace("]", r"\]")):
            eval_main(["--recipe", "pendulum", "--no-progress", "--out", str(out), override])
        assert not out.exists()


def test_a_clip_epsilon_the_objective_refuses_stops_crit_evolve_before_round_0(tmp_path, capsys):
    """``loss.clip_epsilon=1.5``: OfflinePPOLoss takes (0, 1); the schema says so before anything runs."""
    from torchrl_crit.evolve.cli import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "maniskill", "--run-dir", str(run_dir), "--no-progress", "loss=offline_ppo",
              "loss.clip_epsilon=1.5"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "loss.clip_epsilon=1.5: must lie in (0, 1)" in err, err[-2000:]
    assert not run_dir.exists()


def test_schema_messages_name_key_value_and_what_is_allowed():
    folder = recipe_path("gym_force")
    with initialize_config_dir(config_dir=str(folder), version_base=None):
        bad = compose(config_name="config", overrides=["optim=critic", "optim.steps=100"])
    with pytest.raises(RecipeConfigError, match="optim.critic_warmup=3000 exceeds optim.steps=100"):
        validate_recipe_config(bad, folder)


def test_help_lists_recipes_groups_options_and_no_progress():
    result = subprocess.run([sys.executable, "-m", "torchrl_crit.evolve.cli", "--help"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0
    for recipe in shipped_recipes():
        assert f"  {recipe}:" in result.stdout, recipe
    assert "perturbation: bump_grid, flat_obstacles, obstacles, paper, rare" in result.stdout  # go2's options
    assert "--no-progress" in result.stdout and "no tqdm bars" in result.stdout
    assert "experiment: trip" in result.stdout and "+experiment=option" in result.stdout  # the pendulum's preset


TRIP_STUDY = Path(__file__).resolve().parents[1] / "studies" / "evolve_effect" / "results" / "evolve_effect_trip_experiment_3rounds_5seeds.json"
sys.path.insert(0, str(TRIP_STUDY.parents[1]))

from evolve_effect import compose_study_config  # noqa: E402  (studies/evolve_effect/evolve_effect.py: what the study composes)


def test_the_trip_experiment_is_the_study_its_readme_reports():
    """``+experiment=trip`` composes to the config of the 5 x 3 study it cites (the overrides its results file
    records), so the preset cannot drift from the measured settings; a changed default of the recipe would show
    here too."""
    results = json.loads(TRIP_STUDY.read_text())
    assert results["seeds"] == 5 and results["rounds"] == 3 and "+experiment=trip" not in results["overrides"]
    measured = compose_study_config(0, 3, results["overrides"])
    preset = compose_study_config(0, 3, ["+experiment=trip"])
    default = compose_study_config(0, 3, [])
    assert OmegaConf.to_container(preset) == OmegaConf.to_container(measured)
    assert preset.env.trip_steps == 5 and preset.loop.finetune_candidates == 2 and preset.eval.evaluator
    assert default.env.get("trip_steps") != 5 and default.loop.round0_episodes == 2000  # a preset, not a default


# -- eval.reference: a stored MC reference belongs to a run only in the regime it was measured in ---------------
def _go2_config(overrides=()):
    folder = recipe_path("go2")
    with initialize_config_dir(config_dir=str(folder), version_base=None):
        return compose(config_name="config", overrides=list(overrides)), folder


def test_a_reference_is_found_for_its_own_regime_only():
    """The quick recipe's default folder finds the bump_grid reference for the default regime, the obstacles one
    for perturbation=obstacles (the stratified flat_obstacles one for its regime), and none for a regime no reference was measured in (the report says so)."""
    from torchrl_crit.config.reference import load_reference

    cfg, folder = _go2_config()
    found = load_reference("reference", cfg, folder)
    assert found["path"].endswith("go2_bump_grid.json") and found["episodes"] >= 5000
    cfg, _ = _go2_config(["perturbation=obstacles", "eval.reference=reference"])
    assert load_reference("reference", cfg, folder)["path"].endswith("go2_obstacles.json")
    cfg, _ = _go2_config(["perturbation=flat_obstacles"])  # the stratified reference reads the same way
    found = load_reference("reference", cfg, folder)
    assert found["path"].endswith("go2_flat_obstacles.json") and found["low"] < found["rate"] < found["high"]
    cfg, _ = _go2_config(["perturbation.height_range=[-0.1,0.1]"])
    assert load_reference("reference", cfg, folder) is None
    validate_recipe_config(cfg, folder)  # a folder without this regime's reference is not an error


@pytest.mark.parametrize("perturbation", ["bump_grid", "rare", "tail", "paper", "obstacles", "flat_obstacles"])
def test_every_go2_regime_validates_for_crit_evolve(perturbation):
    """Each shipped Go2 regime composes into a config the loop can run: its guided proposal suits its two-stage cells."""
    cfg, folder = _go2_config([f"perturbation={perturbation}"])
    validate_recipe_config(cfg, folder)


def test_a_proposal_the_two_stage_draw_refuses_fails_before_anything_runs(tmp_path, capsys):
    """kappa value with cells_per_dim is refused by the schema, not by the collector after round 0."""
    from torchrl_crit.evolve.cli import main

    cfg, folder = _go2_config(["perturbation.proposal.kappa=value", "perturbation.proposal.beta=1.0"])
    with pytest.raises(RecipeConfigError, match="two-stage proposal takes kappa 'identity' or 'exp'.*got kappa 'value'"):
        validate_recipe_config(cfg, folder)
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit):
        main(["--recipe", "go2", "--run-dir", str(run_dir), "--no-progress", "perturbation=flat_obstacles",
              "+perturbation.proposal.defensive_weight=0.4"])
    assert "defensive_weight 0.4" in capsys.readouterr().err and not run_dir.exists()


@pytest.mark.parametrize("overrides, message", [
    (["perturbation.height_range=[-0.1,0.1]"], "perturbation.height_range: reference [-0.05, 0.05], run [-0.1, 0.1]"),
    (["env.terrain.max_steps=30"], "env.terrain.max_steps: reference 40, run 30"),
    (["env.baseline={other}"], "env.baseline: reference sha256"),
])
def test_a_reference_file_of_another_regime_is_a_clear_error(tmp_path, capsys, overrides, message):
    """A reference file named outright must be the run's regime: crit-evolve stops before writing anything."""
    import torch

    from torchrl_crit.evolve.cli import main

    state = torch.load(recipe_path("go2") / "baseline.pt", weights_only=True)  # another actor of the same layout
    state["actor"] = {k: v + 0.01 for k, v in state["actor"].items()}
    torch.save(state, tmp_path / "other.pt")
    overrides = [o.format(other=tmp_path / "other.pt") for o in overrides]
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "go2", "--run-dir", str(run_dir), "--no-progress",
              "eval.reference=reference/go2_bump_grid.json", *overrides])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "was measured in another regime" in err and message in err, err[-2000:]
    assert "eval.reference=null" in err and "Traceback" not in err and not run_dir.exists()
    # the proposal steers q, not P: another proposal is the same regime
    cfg, folder = _go2_config(["eval.reference=reference/go2_bump_grid.json",
                               "perturbation.proposal.beta=5.0"])
    validate_recipe_config(cfg, folder)


@pytest.mark.parametrize("override, message", [
    ("loss.candidate_samples=0", "loss.candidate_samples=0: must be a whole number >= 1"),
    ("loss.candidate_samples=2.5", "loss.candidate_samples"),
    ("loss.candidate_uniform_share=1.0", "loss.candidate_uniform_share=1.0: must be in [0, 1)"),
])
def test_bad_failure_critic_candidate_draws_stop_before_anything_runs(tmp_path, capsys, override, message):
    from torchrl_crit.evolve.cli import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "gym_force", "--run-dir", str(run_dir), "--no-progress", "loss=failure_critic_bc", "optim=critic",
              override])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and "Traceback" not in err, err[-2000:]
    assert not run_dir.exists()


# Each domain group field -> another valid value (one override each): a field the schema takes but no
# consumer reads would be a silently ignored setting (as `+env.push_scal=16` was).
_ALTERNATIVES = {
    "pendulum": {"env.push_scale": 10.0, "env.tail": 2.0, "env.horizon": 30, "env.dt": 0.04, "env.gravity": 9.0,
                 "env.kp": 15.0, "env.kd": 3.0, "env.max_torque": 5.0, "env.weakness": 0.5,
                 "env.residual_scale": 1.0, "env.fail_angle": 0.7, "env.init_angle": "[0.05,0.1]",
                 "env.trip_steps": 3, "perturbation.points_per_dim": 9},
    "gym_force": {"env.env_id": "InvertedDoublePendulum-v5", "env.body": "pole2", "env.horizon": 40,
                  "perturbation.points_per_dim": 9, "perturbation.force_scale": 10.0,
                  "perturbation.cells_per_dim": 11},
    "go2": {"env.parallel": True, "env.terrain": "{max_steps:30}", "perturbation.points_per_dim": 20,
            "perturbation.forward_range": "[0.2,0.8]", "perturbation.lateral_range": "[-0.2,0.2]",
            "perturbation.radius_range": "[0.2,0.5]", "perturbation.height_range": "[-0.04,0.04]",
            "perturbation.cells_per_dim": 2, "perturbation.height_tail": 3.0,
            "perturbation.height_weights": "[1,1,1,1,1,1,1,1,1,2]", "perturbation.height_levels": 20},
    "maniskill": {"env.tasks": "[PegInsertionSide-v1]", "env.one_hot_tasks": "[PegInsertionSide-v1,StackCube-v1]",
                  "env.horizon": 60, "env.sim_backend": "gpu", "env.task_heads": False,
                  "perturbation.points_per_dim": 9, "perturbation.force_scale": 0.3, "perturbation.target": "peg"},
}
_CRITICALITY = {"criticality.hidden": "[16]", "criticality.last_k": 2, "criticality.negative_keep": 0.5,
                "criticality.fit": "{epochs:3}"}
_ELSEWHERE = {"domain", "baseline", "actor_hidden", "proposal"}  # the registry, load_actor, make_proposal


def _fingerprint(cfg):
    from torchrl_crit.config.groups import hidden_widths, make_fit_config
    from torchrl_crit.config.registry import make_domain

    domain = make_domain(cfg.env, cfg.perturbation, cfg.criticality)
    model = domain.make_criticality_model(hidden_widths(cfg.criticality))
    return (repr(getattr(domain, "config", None)), repr(domain.labeling), sum(p.numel() for p in model.parameters()),
            repr(make_fit_config(cfg.criticality, 0)))


@pytest.mark.parametrize("recipe", sorted(_ALTERNATIVES))
def test_every_domain_group_field_has_a_consumer(recipe):
    """Walk every field of the recipe's env / perturbation / criticality schemas: the table names each, and
    changing it changes what its consumer built (the domain's config, its labels, the network, the fit)."""
    import dataclasses

    from torchrl_crit.config.domain_schema import CriticalitySchema
    from torchrl_crit.config.registry import DOMAIN_SCHEMAS

    if recipe == "maniskill":
        pytest.importorskip("mani_skill")
    env_schema, perturbation_schema = DOMAIN_SCHEMAS[recipe]
    fields = ({f"env.{f.name}" for f in dataclasses.fields(env_schema)}
              | {f"perturbation.{f.name}" for f in dataclasses.fields(perturbation_schema)}
              | {f"criticality.{f.name}" for f in dataclasses.fields(CriticalitySchema)})
    fields = {f for f in fields if f.split(".")[1] not in _ELSEWHERE}
    table = {**_ALTERNATIVES[recipe], **_CRITICALITY}
    assert fields == set(table), f"schema fields without an alternative here: {sorted(fields - set(table))}"
    folder = recipe_path(recipe)
    with initialize_config_dir(config_dir=str(folder), version_base=None):
        base = _fingerprint(compose(config_name="config"))
        for key, value in table.items():
            cfg = compose(config_name="config", overrides=[f"++{key}={value}"])
            assert _fingerprint(cfg) != base, f"{recipe}: {key}={value} changed nothing its consumer built"
