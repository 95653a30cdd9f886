"""The loop's Ray backend (``collector=ray``) against a local Ray instance started here."""

import pytest
import torch

pytest.importorskip("mujoco")
ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _evolve(tmp_path, backend):
    from hydra import compose, initialize_config_dir

    from torchrl_crit.config.recipes import recipe_path
    from torchrl_crit.evolve.loop import Evolve

    recipe = recipe_path("gym_force")
    overrides = ["perturbation.points_per_dim=3", "perturbation.force_scale=60", "env.horizon=25",
                 f"collector={'ray' if backend == 'ray' else 'serial'}", "collector.num_envs=2",
                 "collector.frames_per_batch=50"]
    with initialize_config_dir(config_dir=str(recipe), version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    return Evolve(cfg, tmp_path / backend, recipe_dir=recipe, progress=False)


@pytest.mark.slow
def test_ray_backend_gives_the_local_episodes_and_more(local_ray, tmp_path):
    """Collector 0 on Ray runs the local collector's env (same seed): its episodes are identical."""
    local = _evolve(tmp_path, "local")
    remote = _evolve(tmp_path, "ray")
    policy = local.baseline()
    crit = local.domain.make_criticality_model().eval()
    kwargs = dict(mode="guided", seed=11, desc="x", keep_steps=True)
    on_ray = remote.episodes(policy, crit, n=8, **kwargs)  # 2 collectors x 2 envs, 2 episodes each
    here = local.episodes(policy, crit, n=4, **kwargs)  # 1 collector x 2 envs, 2 episodes each
    assert len(on_ray) == 8 and len(here) == 4
    torch.testing.assert_close(on_ray.failed[:4], here.failed)
    torch.testing.assert_close(on_ray.log_weight[:4], here.log_weight)
    torch.testing.assert_close(on_ray.length[:4], here.length)
    # the second collector ran other seeds (different episodes), and every episode is whole
    assert not torch.equal(on_ray.log_weight[4:], here.log_weight)
    steps = on_ray.steps
    for e in range(8):
        episode = steps[steps["episode"] == e]
        assert episode["step"].tolist() == list(range(int(on_ray.length[e])))
        torch.testing.assert_close(episode["log_step_weight"].sum(), on_ray.log_weight[e])
        ends = episode["next", "done"].reshape(-1)
        assert ends[-1] and not ends[:-1].any()


def _ray_collector_pids(state: str) -> list[int]:
    """PIDs of the Ray worker processes whose title is ``ray::Collector.<state>`` (Ray names its workers so)."""
    import glob

    pids = []
    for path in glob.glob("/proc/[0-9]*/cmdline"):
        try:
            title = open(path, "rb").read().split(b"\0")[0].decode(errors="replace")
        except OSError:
            continue
        if title.startswith(f"ray::Collector.{state}"):
            pids.append(int(path.split("/")[2]))
    return pids


@pytest.mark.slow
def test_a_collector_worker_killed_mid_round_loses_or_duplicates_no_episode(local_ray, tmp_path):
    """Issue #51: SIGKILL one Ray collector worker while it collects round 0. The unit collects again from
    its seeds (a warning says so) and ends with exactly the episodes of an undisturbed run: the same episode
    ids, lengths, failures and weights, none missing, none twice."""
    import functools
    import os
    import signal
    import threading
    import time

    from torchrl_crit.evolve.round0 import round0_collect

    clean, hit = _evolve(tmp_path / "clean", "ray").context, _evolve(tmp_path / "hit", "ray").context
    for ctx in (clean, hit):
        ctx.loop.round0_episodes = 40
    clean.unit("round0_collect", functools.partial(round0_collect, clean))
    killed: list[int] = []

    def kill_one_mid_round() -> None:
        deadline = time.monotonic() + 240
        while not killed and time.monotonic() < deadline:
            running = _ray_collector_pids("next")  # collecting batches, not starting up
            if running:
                os.kill(running[0], signal.SIGKILL)
                killed.append(running[0])
            time.sleep(0.02)

    killer = threading.Thread(target=kill_one_mid_round, daemon=True)
    killer.start()
    with pytest.warns(RuntimeWarning, match="a Ray collector worker died mid-collection"):
        hit.unit("round0_collect", functools.partial(round0_collect, hit))
    killer.join(timeout=5)
    assert killed and hit.run.is_done("round0_collect")
    assert hit.run.metric("round0_collect")["episodes"] == clean.run.metric("round0_collect")["episodes"] == 40
    ours, theirs = hit.run.load_rollouts("round0"), clean.run.load_rollouts("round0")
    assert sorted(set(ours["episode"].tolist())) == list(range(40))
    for key in ("episode", "step", "log_step_weight", "action"):
        torch.testing.assert_close(ours[key], theirs[key])
