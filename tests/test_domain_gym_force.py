"""The push-force domain and whole-episode collection on InvertedPendulum."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector

from torchrl_crit import failure_rate, keys
from torchrl_crit.data.rollouts import collect_episodes
from torchrl_crit.domains.gym_force import GymForceConfig, GymForceDomain

pytest.importorskip("mujoco")

GAINS = torch.tensor([1.0, 10.0, 1.0, 2.0])


def pd_policy():
    return TensorDictModule(lambda obs: (obs @ GAINS).clamp(-3, 3).unsqueeze(-1),
                            in_keys=["observation"], out_keys=["action"])


def _collect(domain, env_fn, episodes):
    return collect_episodes(
        lambda total: Collector(env_fn, pd_policy(), frames_per_batch=200, total_frames=total),
        episodes, domain.failed, progress=False)


def test_dims_and_specs():
    from torchrl.envs.utils import check_env_specs

    domain = GymForceDomain(GymForceConfig(points_per_dim=5, horizon=20))
    assert domain.observation_dim == 4 and domain.criticality_input_dim == 7
    env = domain.make_env(domain.make_criticality_model().eval(), num_envs=2)
    check_env_specs(env)


def test_no_force_never_fails_and_big_force_always_fails():
    calm = GymForceDomain(GymForceConfig(force_scale=0.0, points_per_dim=3, horizon=30))
    model = calm.make_criticality_model().eval()
    records = _collect(calm, lambda: calm.make_env(model, mode="uniform", seed=1), 10)
    assert len(records) == 10 and not records.failed.any() and (records.length == 30).all()
    storm = GymForceDomain(GymForceConfig(force_scale=200.0, points_per_dim=3, horizon=30))
    records = _collect(storm, lambda: storm.make_env(model, mode="uniform", seed=1), 10)
    assert records.failed.all() and (records.length < 30).all()


def test_collected_episodes_carry_exact_weights_and_steps():
    domain = GymForceDomain(GymForceConfig(force_scale=25.0, points_per_dim=5, horizon=30))
    model = domain.make_criticality_model().eval()
    records = _collect(domain, lambda: domain.make_env(model, mode="guided", seed=2, num_envs=2), 12)
    steps = records.steps
    assert steps["episode"].max() == 11 and int(records.length.sum()) == steps.numel()
    for e in range(12):
        ep = steps[steps["episode"] == e]
        torch.testing.assert_close(ep[keys.LOG_STEP_WEIGHT].sum(), records.log_weight[e])
        assert ep["step"].tolist() == list(range(len(ep)))
    inputs = domain.criticality_inputs(steps)
    assert inputs.shape == (steps.numel(), 7)
    labels = domain.labeling(steps["episode"], steps["step"], records.failed.long())
    assert labels.label.numel() > 0
    est = failure_rate(records.failed, records.log_weight)
    assert est.n == 12 and est.method == "importance_sampling"


def test_collect_episodes_stitches_batches_and_takes_first_episodes_per_env():
    from tensordict import TensorDict

    def batch(done_rows):
        done = torch.tensor(done_rows, dtype=torch.bool)[..., None]
        b, t = done.shape[:2]
        return TensorDict({"observation": torch.zeros(b, t, 1), "next": {"done": done, "terminated": done,
                           keys.EPISODE_LOG_WEIGHT: torch.zeros(b, t, dtype=torch.float64)}}, [b, t])

    batches = [
        batch([[0, 0, 1, 0], [0, 0, 0, 0]]),  # env 0: a 3-step episode, then one that goes on
        batch([[0, 0, 0, 1], [0, 1, 0, 0]]),  # env 0: it ends after 5 steps; env 1: a 6-step one
        batch([[1, 1, 1, 1], [0, 0, 1, 1]]),
    ]

    class FakeCollector:
        def __iter__(self):
            return iter(batches)

        def shutdown(self):
            pass

    records = collect_episodes(lambda total: FakeCollector(), 4, lambda ep: True, progress=False)
    # first two episodes of env 0 (3, 5 steps), then env 1's (6, 3 steps): stitched across batches
    assert records.length.tolist() == [3, 5, 6, 5]
    assert records.steps.numel() == 19


def test_sub_envs_of_a_batched_env_get_their_own_seeds(monkeypatch):
    from torchrl_crit.domains.base import SUB_ENV_SEED_STRIDE, sub_env_seed

    domain = GymForceDomain()
    monkeypatch.setattr(domain, "make_base_env", lambda seed: seed)
    seeds = [factory() for factory in domain.sub_env_factories(3, 5)]
    assert seeds == [5, 5 + SUB_ENV_SEED_STRIDE, 5 + 2 * SUB_ENV_SEED_STRIDE] == [sub_env_seed(5, i) for i in range(3)]
