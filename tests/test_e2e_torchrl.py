"""End to end on a real MuJoCo env: collect guided and uniform rollouts with TorchRL collectors,
store them, sample by episode weight, take AWR-BC steps, and route between two policies."""

import copy

import numpy as np
import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.envs import DoubleToFloat, ExplorationType, GymEnv, TransformedEnv
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_crit import (
    ApplyPerturbation,
    AWRBCLoss,
    CriticalityMLP,
    CriticalPerturbation,
    EpisodeWeightSampler,
    MujocoBodyForce,
    PerturbationSpace,
    ProposalConfig,
    RoutedPolicy,
    assign_episode_log_weight,
    keys,
    monte_carlo_return,
)
from torchrl_crit.data.samplers import EPISODE_FINAL_LOG_WEIGHT

pytest.importorskip("mujoco")
SPACE = PerturbationSpace.grid(5, dims=3)  # 125 push directions/magnitudes


def _criticality():
    """C = sigmoid(3 relu(10 angle - 3 f_x) - 2): pushes along -x are critical, more so when the
    torso leans (obs[1] is its angle), so max C varies from state to state."""
    model = CriticalityMLP(11 + 3, (1,), head="logit").eval()
    with torch.no_grad():
        model.first_linear.weight.zero_()
        model.first_linear.bias.zero_()
        model.first_linear.weight[0, 11] = -3.0  # the x-force input
        model.first_linear.weight[0, 1] = 10.0  # the torso angle
        model.head.weight.fill_(3.0)
        model.head.bias.fill_(-2.0)
    return model


CRITICALITY = _criticality()


def _make_env(mode, seed):
    def make():
        env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
        env.append_transform(ApplyPerturbation(MujocoBodyForce("torso", scale=40.0), SPACE))
        env.append_transform(CriticalPerturbation(SPACE, CRITICALITY, mode=mode, seed=seed,
                                                  proposal=ProposalConfig(epsilon=0.1)))
        env.set_seed(seed)
        return env
    return make


def _actor():
    torch.manual_seed(1)
    net = TensorDictModule(nn.Sequential(nn.Linear(11, 32), nn.Tanh(), nn.Linear(32, 6), NormalParamExtractor()),
                           in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              spec=GymEnv("Hopper-v5").action_spec, return_log_prob=False)


def _value():
    torch.manual_seed(2)
    return TensorDictModule(nn.Sequential(nn.Linear(11, 32), nn.Tanh(), nn.Linear(32, 1)),
                            in_keys=["observation"], out_keys=["state_value"])


def _collect(mode, policy, frames, seed):
    collector = Collector(_make_env(mode, seed), policy, frames_per_batch=frames, total_frames=frames)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    batch = assign_episode_log_weight(batch)
    batch = monte_carlo_return(batch, gamma=0.99)
    batch["action"] = batch["action"].clamp(-0.999, 0.999)
    return batch


@pytest.mark.slow
def test_collect_store_sample_finetune_route(tmp_path):
    actor, value = _actor(), _value()
    guided = _collect("guided", actor, 600, seed=0)
    uniform = _collect("uniform", actor, 600, seed=1)

    # uniform collection has unit weights; guided collection has the exact P/q weights
    assert guided[EPISODE_FINAL_LOG_WEIGHT].abs().max() > 0.1
    torch.testing.assert_close(uniform[EPISODE_FINAL_LOG_WEIGHT], torch.zeros(600, dtype=torch.float64))
    # guided draws prefer the critical (-x) forces; uniform ones do not
    assert (guided[keys.PERTURBATION][:, 0] < 0).float().mean() > 0.6
    assert abs((uniform[keys.PERTURBATION][:, 0] < 0).float().mean() - 0.4) < 0.1  # 2 of 5 x-levels < 0
    # critical draws get w < 1 (q > P there), nominal ones w > 1, on average
    crit = guided[keys.PERTURBATION][:, 0] < 0
    assert guided[keys.LOG_STEP_WEIGHT][crit].mean() < 0 < guided[keys.LOG_STEP_WEIGHT][~crit].mean()

    # store both rounds in one memmap buffer (history merged) and sample by W
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(2000, scratch_dir=tmp_path), sampler=EpisodeWeightSampler(),
                                batch_size=256, generator=torch.Generator().manual_seed(0))
    rb.extend(guided.reshape(-1))
    rb.extend(uniform.reshape(-1))
    probs = rb.sampler.probabilities(rb.storage)
    stored = rb.storage.get(torch.arange(len(rb)))[EPISODE_FINAL_LOG_WEIGHT]
    torch.testing.assert_close(probs, torch.softmax(stored, 0))
    draws = torch.cat([rb.sample(return_info=True)[1]["index"] for _ in range(40)])
    counts = np.bincount(draws.numpy(), minlength=len(rb))
    heavy, light = stored > stored.median(), stored < stored.median()
    assert counts[heavy.numpy()].sum() > counts[light.numpy()].sum()

    # AWR-BC steps on W-sampled batches lower the loss on a held-out batch
    base_actor = copy.deepcopy(actor)
    loss_fn = AWRBCLoss(actor, value, lambda_aw=1.0, lambda_bc=1.0, lambda_v=1.0, beta=1.0)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=3e-3)
    held_out = rb.sample(512)

    def total(td):
        out = loss_fn(td)
        return out["loss_policy"] + out["loss_value"]

    before = total(held_out).item()
    for _ in range(60):
        loss = total(rb.sample())
        optim.zero_grad()
        loss.backward()
        optim.step()
    after = total(held_out).item()
    assert after < before - 0.1, (before, after)

    # route: finetuned where max C >= tau, base elsewhere, inside a collector
    tau = float(guided[keys.MAX_CRITICALITY].median())
    routed = RoutedPolicy(base_actor, actor, tau=tau)
    collector = Collector(_make_env("guided", 5), routed, frames_per_batch=200, total_frames=200,
                          exploration_type=ExplorationType.DETERMINISTIC)
    batch = next(iter(collector))
    collector.shutdown()
    decision = batch[keys.ROUTED_TO_FINETUNED]
    assert torch.equal(decision, batch[keys.MAX_CRITICALITY] >= tau)
    assert decision.any() and (~decision).any()
    with torch.no_grad():
        from torchrl.envs.utils import set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            fine = actor(batch.select("observation").clone())["action"]
            base = base_actor(batch.select("observation").clone())["action"]
    expected = torch.where(decision[:, None], fine, base)
    torch.testing.assert_close(batch["action"], expected, rtol=1e-5, atol=1e-5)
