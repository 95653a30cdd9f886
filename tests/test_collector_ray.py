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
