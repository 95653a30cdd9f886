"""The run directory against a user's mistakes and faults: one process per run dir, no stale config, paths
checked before work (issue #51): exit status 2 with the message, nothing written or changed on disk."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from torchrl_crit.evolve.rundir import RunDir, RunDirInUse

CLI = [sys.executable, "-m", "torchrl_crit.evolve.cli", "--no-progress"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_lock_is_exclusive_names_its_holder_and_goes_with_its_process(tmp_path):
    run = RunDir(tmp_path / "run")
    with run.lock():
        assert (run.path / ".lock").read_text() == str(os.getpid())
        with pytest.raises(RunDirInUse, match=rf"in use by another process \(PID {os.getpid()}\)"), run.lock():
            pass  # a second open file description of the same lock: refused, as another process is
    with run.lock():  # released on exit: the next holder gets it
        pass
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom torchrl_crit.evolve.rundir import RunDir\n"
        f"with RunDir({str(run.path)!r}).lock():\n    print('held', flush=True)\n    time.sleep(600)\n")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirInUse, match=rf"PID {holder.pid}\)"), run.lock():
            pass
    finally:
        holder.kill()
        holder.wait()
    with run.lock():  # a killed holder leaves no stale lock
        pass


def test_a_second_crit_evolve_on_a_run_dir_in_use_exits_2_naming_the_first_and_writes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    run = RunDir(run_dir)
    with run.lock():  # the first crit-evolve, holding the run dir
        before = _snapshot(run_dir)
        second = subprocess.run([*CLI, "--recipe", "gym_force", "--run-dir", str(run_dir)], capture_output=True,
                                text=True, timeout=600)
        assert second.returncode == 2, second.stderr[-2000:]
        assert f"in use by another process (PID {os.getpid()})" in second.stderr and "Traceback" not in second.stderr
        assert _snapshot(run_dir) == before and not (run_dir / "config.yaml").exists()


def _gym_force_cfg(*overrides):
    from hydra import compose, initialize_config_dir

    from torchrl_crit.config.recipes import recipe_path

    folder = recipe_path("gym_force")
    with initialize_config_dir(config_dir=str(folder), version_base=None):
        return compose(config_name="config", overrides=list(overrides)), folder


def test_a_run_without_completed_units_rewrites_its_config_and_one_with_units_keeps_it(tmp_path):
    """A failed start (config written, no unit done) leaves no stale config for the next start to resume from."""
    from torchrl_crit.evolve.context import RunContext

    run_dir = tmp_path / "run"
    stale, folder = _gym_force_cfg("seed=7")
    RunContext(stale, run_dir, recipe_dir=folder, progress=False)
    assert OmegaConf.load(run_dir / "config.yaml").seed == 7
    fresh, _ = _gym_force_cfg("seed=1")
    RunContext(fresh, run_dir, recipe_dir=folder, progress=False)  # no unit done: the new start's config
    assert OmegaConf.load(run_dir / "config.yaml").seed == 1 and (run_dir / "recipe.json").exists()
    RunDir(run_dir).mark_done("baseline_mc", {"rate": 0.0})
    RunContext(stale, run_dir, recipe_dir=folder, progress=False)  # units done: the saved config stands
    assert OmegaConf.load(run_dir / "config.yaml").seed == 1


def _damage_metrics(run_dir):
    RunDir(run_dir).mark_done("baseline_mc", {"rate": 0.1})
    RunDir(run_dir).mark_done("round0_collect", {"episodes": 10})
    text = (run_dir / "metrics.jsonl").read_text()
    (run_dir / "metrics.jsonl").write_text(text[:-12])  # the last record cut mid-line


@pytest.mark.parametrize("damage, says", [
    (lambda run_dir: (run_dir / "config.yaml").write_text("loop: [unclosed\n  rounds: 2"),
     "config.yaml is not the run's config (ParserError"),
    (lambda run_dir: (run_dir / "config.yaml").write_text("- a\n- list\n"), "not a mapping of groups"),
    (lambda run_dir: (run_dir / "recipe.json").write_text('{"recipe_dir": '), "recipe.json is damaged (JSONDecodeError"),
    (lambda run_dir: (run_dir / "recipe.json").write_text('{"recipe": 1}'), "recipe.json is damaged (KeyError"),
    (_damage_metrics, "metrics.jsonl line 2 is not a unit's record (JSONDecodeError"),
])
def test_resume_of_a_damaged_run_dir_exits_2_with_the_file_and_changes_nothing(tmp_path, capsys, damage, says):
    """A run's files damaged from outside (a truncated metrics.jsonl line, an unparsable config.yaml or
    recipe.json): --resume names the file and the way on; no traceback, nothing on disk changed."""
    from torchrl_crit.evolve.cli import main
    from torchrl_crit.evolve.context import RunContext

    run_dir = tmp_path / "run"
    cfg, folder = _gym_force_cfg()
    RunContext(cfg, run_dir, recipe_dir=folder, progress=False)
    damage(run_dir)
    before = _snapshot(run_dir)
    with pytest.raises(SystemExit) as stop:
        main(["--run-dir", str(run_dir), "--resume", "--recipe", "gym_force", "--no-progress"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and says in err and "Traceback" not in err, err[-2000:]
    after = _snapshot(run_dir)
    after.pop(".lock", None)  # the lock's file (its flock went with the process; removing the file would race)
    assert after == before


@pytest.mark.parametrize("override", ["seed=abc", "seed=1.5", "seed=-1", "seed=true"])
def test_a_seed_that_is_not_a_whole_number_stops_crit_evolve_before_anything_is_written(tmp_path, capsys, override):
    from torchrl_crit.evolve.cli import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "gym_force", "--run-dir", str(run_dir), "--no-progress", override])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "must be a whole number >= 0" in err and "Traceback" not in err
    assert not run_dir.exists()


def test_resume_takes_the_runs_recipe_and_refuses_another(tmp_path, capsys):
    from torchrl_crit.evolve.cli import main
    from torchrl_crit.evolve.context import RunContext

    run_dir = tmp_path / "run"
    cfg, folder = _gym_force_cfg()
    RunContext(cfg, run_dir, recipe_dir=folder, progress=False)
    before = _snapshot(run_dir)
    with pytest.raises(SystemExit) as stop:
        main(["--run-dir", str(run_dir), "--resume", "--recipe", "pendulum", "--no-progress"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "was started from recipe" in err and "drop --recipe" in err
    assert _snapshot(run_dir) == before
    (tmp_path / "file").write_text("x")
    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "gym_force", "--run-dir", str(tmp_path / "file"), "--no-progress"])
    assert stop.value.code == 2 and "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--out", "--save-criticality"])
def test_crit_eval_checks_its_output_paths_before_the_work(tmp_path, capsys, flag):
    from torchrl_crit.evaluate.cli import main

    (tmp_path / "a_file").write_text("x")
    for bad, reason in ((tmp_path, "is a folder"), (tmp_path / "a_file" / "r.json", "is a file, not a folder")):
        assert main(["--recipe", "pendulum", "--no-progress", flag, str(bad)]) == 2
        err = capsys.readouterr().err
        assert reason in err and flag in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]  # nothing written


def _interrupt_once_working(cmd, tmp_path):
    """Start ``cmd``, wait for its first progress bar (the work has begun), send SIGINT; its exit and stderr."""
    import select
    import signal

    # a job started in the background by a shell (as CI may run) inherits SIGINT ignored, and Python keeps it so:
    # the child gets the default disposition back, as a terminal's Ctrl-C would find it
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        ready, _, _ = select.select([proc.stderr], [], [], 300)
        assert ready, "no progress output within 300 s"
        first = proc.stderr.read1(4096)
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, (first + rest).decode(errors="replace")


def test_ctrl_c_ends_crit_eval_with_130_and_no_traceback(tmp_path):
    out = tmp_path / "r.json"
    rc, err = _interrupt_once_working([sys.executable, "-m", "torchrl_crit.evaluate.cli", "--recipe", "pendulum",
                                       "--mc", "--out", str(out), "evaluation.rel_half_width=0.001",
                                       "evaluation.max_episodes=100000000"], tmp_path)
    assert rc == 130 and "crit-eval: interrupted" in err and "Traceback" not in err, err[-2000:]
    assert not out.exists() and not list(tmp_path.glob(".r.json*"))  # nothing half-written


def test_ctrl_c_ends_crit_evolve_with_130_and_the_way_on(tmp_path):
    run_dir = tmp_path / "run"
    rc, err = _interrupt_once_working([sys.executable, "-m", "torchrl_crit.evolve.cli", "--recipe", "gym_force",
                                       "--run-dir", str(run_dir)], tmp_path)
    assert rc == 130 and "Traceback" not in err, err[-2000:]
    assert f"continue with crit-evolve --run-dir {run_dir} --resume" in err


def test_an_unknown_recipe_is_a_users_error_of_the_command_given_it(tmp_path, capsys):
    from torchrl_crit.evaluate.cli import main as eval_main
    from torchrl_crit.evolve.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["--recipe", "no_such_recipe", "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.startswith("crit-evolve: no recipe 'no_such_recipe'") and "go2" in err
    assert eval_main(["--recipe", "no_such_recipe"]) == 2
    assert capsys.readouterr().err.startswith("crit-eval: no recipe 'no_such_recipe'")
    assert not (tmp_path / "run").exists()


def test_crit_eval_says_what_a_wrong_checkpoint_holds(tmp_path, capsys):
    """Random bytes, an empty file, a bare tensor, a policy given as --criticality: status 2, no traceback, and
    never the advice to load an untrusted file with weights_only=False."""
    import torch

    from torchrl_crit.evaluate.cli import main

    (tmp_path / "random.pt").write_bytes(os.urandom(256))
    (tmp_path / "empty.pt").write_bytes(b"")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    torch.save({"actor": {"w": torch.zeros(1)}}, tmp_path / "policy.pt")
    for flag, name, says in (("--policy", "random.pt", "is not a torch checkpoint"),
                             ("--policy", "empty.pt", "is not a torch checkpoint"),
                             ("--policy", "tensor.pt", "holds a Tensor, not a policy checkpoint"),
                             ("--criticality", "random.pt", "is not a torch checkpoint"),
                             ("--criticality", "policy.pt", "is not a criticality checkpoint"),
                             ("--criticality", "missing.pt", "no criticality checkpoint at")):
        assert main(["--recipe", "pendulum", "--no-progress", flag, str(tmp_path / name)]) == 2, (flag, name)
        err = capsys.readouterr().err
        assert says in err and "weights_only=False" not in err and "Traceback" not in err, (flag, name, err)


@pytest.mark.parametrize("override, says", [("env=nosuch", "Could not find 'env/nosuch'"),
                                            ("evaluation.no_such_key=1", "Could not override 'evaluation.no_such_key'")])
def test_crit_eval_overrides_that_do_not_compose_exit_2_without_a_traceback(tmp_path, capsys, override, says):
    from torchrl_crit.evaluate.cli import main

    status = main(["--recipe", "pendulum", "--mc", "--no-progress", "--out", str(tmp_path / "r.json"), override])
    err = capsys.readouterr().err
    assert status == 2 and "do not compose with recipe pendulum" in err and says in err, err
    assert "Traceback" not in err and not list(tmp_path.iterdir())
