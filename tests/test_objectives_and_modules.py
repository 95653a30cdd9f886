"""AWRBCLoss values and gradients; RoutedPolicy decisions."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_crit import AWRBCLoss, RoutedPolicy, keys, monte_carlo_return


class _Affine(nn.Module):
    def __init__(self, weight, bias=0.0):
        super().__init__()
        self.weight = nn.Parameter(torch.tensor(float(weight)))
        self.bias = nn.Parameter(torch.tensor(float(bias)))

    def forward(self, x):
        return self.weight * x + self.bias


class _LocScale(nn.Module):
    def __init__(self):
        super().__init__()
        self.loc = _Affine(2.0)

    def forward(self, x):
        return self.loc(x), torch.ones_like(x)


def _normal_actor():
    net = TensorDictModule(_LocScale(), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=torch.distributions.Normal)


def _value():
    return TensorDictModule(_Affine(0.5), in_keys=["observation"], out_keys=["state_value"])


def _batch():
    return TensorDict({
        "observation": torch.tensor([[1.0], [0.0], [-1.0]]),
        "action": torch.tensor([[1.5], [0.5], [-2.0]]),
        "value_target": torch.tensor([[1.0], [0.0], [-1.0]]),
    }, [3])


def test_loss_matches_hand_computation():
    loss = AWRBCLoss(_normal_actor(), _value(), lambda_aw=0.7, lambda_bc=0.3, lambda_v=2.0, beta=0.5)
    out = loss(_batch())
    obs = torch.tensor([1.0, 0.0, -1.0])
    act = torch.tensor([1.5, 0.5, -2.0])
    ret = torch.tensor([1.0, 0.0, -1.0])
    log_prob = -0.5 * (act - 2.0 * obs) ** 2 - 0.5 * math.log(2 * math.pi)
    value = 0.5 * obs
    adv = ret - value  # [0.5, 0, -0.5]
    omega = 3 * torch.exp(adv / 0.5) / torch.exp(adv / 0.5).sum()
    expected_policy = -((0.7 * omega + 0.3) * log_prob).mean()
    expected_value = 2.0 * ((value - ret) ** 2).mean()
    assert out["loss_policy"].item() == pytest.approx(expected_policy.item(), rel=1e-6)
    assert out["loss_value"].item() == pytest.approx(expected_value.item(), rel=1e-6)
    assert out["loss_aux"].item() == 0.0
    assert out["weight_max"].item() == pytest.approx(omega.max().item(), rel=1e-6)


def test_gradients_flow_only_where_intended():
    actor, value = _normal_actor(), _value()
    loss = AWRBCLoss(actor, value)
    out = loss(_batch())
    out["loss_policy"].backward()
    assert all(p.grad is not None for p in actor.parameters())
    assert all(p.grad is None for p in value.parameters())  # advantages are detached
    actor.zero_grad(set_to_none=True)
    loss(_batch())["loss_value"].backward()
    assert all(p.grad is None for p in actor.parameters())
    assert all(p.grad is not None for p in value.parameters())


def test_large_beta_reduces_to_bc():
    batch = _batch()
    awac = AWRBCLoss(_normal_actor(), _value(), lambda_aw=0.6, lambda_bc=0.4, beta=1e9)(batch)
    bc = AWRBCLoss(_normal_actor(), _value(), lambda_aw=0.0, lambda_bc=1.0)(batch)
    assert awac["loss_policy"].item() == pytest.approx(bc["loss_policy"].item(), rel=1e-6)


def test_tanh_normal_actor_and_aux_term():
    net = TensorDictModule(nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()),
                           in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
    value = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    aux_calls = []

    def aux(td):
        aux_calls.append(1)
        return td["observation"].pow(2).mean(), {"aux_metric": torch.tensor(1.0)}

    loss = AWRBCLoss(actor, value, lambda_aux=0.5, aux_loss=aux)
    td = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 1.8 - 0.9,
                     "value_target": torch.randn(8, 1)}, [8])
    out = loss(td)
    assert torch.isfinite(out["loss_policy"]) and out["loss_aux"] > 0 and aux_calls
    with pytest.raises(ValueError, match="not finite"):
        loss(td.set("action", torch.full((8, 2), float("nan"))))
    with pytest.raises(ValueError, match="aux_loss"):
        AWRBCLoss(actor, value, lambda_aux=1.0)


def test_set_keys():
    loss = AWRBCLoss(_normal_actor(), _value())
    loss.set_keys(value_target="return")
    td = _batch().rename_key_("value_target", "return")
    assert torch.isfinite(loss(td)["loss_value"])


def test_monte_carlo_return_with_sparse_terminal_reward():
    reward = torch.zeros(1, 5, 1)
    reward[0, 2] = -1.0  # failure at step 2 ends the first episode
    done = torch.zeros(1, 5, 1, dtype=torch.bool)
    done[0, 2] = True
    td = TensorDict({"next": {"reward": reward, "done": done}}, [1, 5])
    out = monte_carlo_return(td, gamma=0.9)["value_target"].reshape(-1)
    torch.testing.assert_close(out, torch.tensor([-0.81, -0.9, -1.0, 0.0, 0.0]))


def _const_policy(value):
    return TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 2), float(value)),
                            in_keys=["observation"], out_keys=["action"])


def test_routed_policy_decisions():
    policy = RoutedPolicy(_const_policy(0), _const_policy(1), tau=0.6)
    td = TensorDict({"observation": torch.zeros(4, 3),
                     keys.MAX_CRITICALITY: torch.tensor([0.0, 0.59, 0.6, 0.95])}, [4])
    out = policy(td)
    assert out[keys.ROUTED_TO_FINETUNED].tolist() == [False, False, True, True]
    assert out["action"][:, 0].tolist() == [0.0, 0.0, 1.0, 1.0]
    always = RoutedPolicy(_const_policy(0), _const_policy(1), tau=0.0)(td.clone())
    assert always[keys.ROUTED_TO_FINETUNED].all()
    with pytest.raises(KeyError, match="CriticalPerturbation"):
        policy(TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    with pytest.raises(ValueError, match="tau"):
        RoutedPolicy(_const_policy(0), _const_policy(1), tau=1.5)


def _tanh_actor():
    torch.manual_seed(0)
    net = TensorDictModule(nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()), in_keys=["observation"],
                           out_keys=["loc", "scale"])
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)


def test_crash_hinge_repels_the_mean_action_from_crash_actions():
    from torchrl_crit.objectives import CrashHingeRepulsion

    actor = _tanh_actor()
    obs = torch.randn(64, 3)
    with torch.no_grad():
        mean = actor.get_dist(TensorDict({"observation": obs}, [64])).deterministic_sample
    crash = torch.zeros(64, dtype=torch.bool)
    crash[:16] = True
    td = TensorDict({"observation": obs, "action": mean + 0.05, "crash": crash}, [64])  # crash actions nearby
    hinge = CrashHingeRepulsion(actor, margin=0.5)
    loss, meta = hinge(td)
    assert int(meta["crashes"]) == 16 and meta["crash_distance"] == pytest.approx(0.05 * math.sqrt(2), rel=1e-3)
    # only crash rows count: (0.5 - 0.0707)^2 on 16 of 64 rows
    assert loss.item() == pytest.approx(16 / 64 * (0.5 - 0.05 * math.sqrt(2)) ** 2, rel=1e-3)
    optim = torch.optim.SGD(actor.parameters(), lr=0.5)
    for _ in range(50):
        optim.zero_grad()
        hinge(td)[0].backward()
        optim.step()
    assert hinge(td)[1]["crash_distance"] > 0.2  # pushed away
    far = td.clone().set("action", mean + 1.0)  # farther than the margin: no loss, no gradient
    assert hinge(far)[0].item() == 0.0


def test_filter_crashes_drops_crash_transitions_from_imitation():
    actor, value = _tanh_actor(), TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    td = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 1.8 - 0.9,
                     "value_target": torch.zeros(8, 1), "crash": torch.ones(8, dtype=torch.bool)}, [8])
    assert AWRBCLoss(actor, value, filter_crashes=True).policy_loss(td)[0].item() == 0.0
    assert AWRBCLoss(actor, value).policy_loss(td)[0].item() != 0.0


def test_crash_steps_flags_the_last_steps_of_failed_episodes():
    from torchrl_crit.objectives import crash_steps

    episode = torch.tensor([0, 0, 0, 0, 0, 1, 1, 2, 2, 2, 3])
    terminated = torch.tensor([0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 1.0])
    crash = crash_steps(episode, terminated, 2)
    assert crash.tolist() == [False, False, False, True, True, False, False, False, True, True, True]
    assert not crash_steps(episode, terminated, 0).any()


def test_episode_returns_restart_at_every_episode_and_match_a_direct_sum():
    from torchrl_crit.objectives import episode_returns

    episode = torch.tensor([0, 0, 0, 1, 1, 2])
    reward = torch.tensor([0.0, 0.0, -1.0, 0.0, 0.0, -1.0])
    gamma = 0.9
    expected = torch.tensor([-(gamma**2), -gamma, -1.0, 0.0, 0.0, -1.0])
    torch.testing.assert_close(episode_returns(episode, reward, gamma), expected)


def test_episode_failed_is_any_terminated_step_per_episode():
    from torchrl_crit.core.labels import episode_failed

    failed = episode_failed(torch.tensor([0, 0, 1, 1, 3]), torch.tensor([[0], [1], [0], [0], [1]]).bool())
    assert failed.tolist() == [True, False, False, True]  # episode 2 has no steps: not failed
    assert episode_failed(torch.tensor([0, 0]), torch.tensor([1, 0]), num_episodes=3).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="one flag per step"):
        episode_failed(torch.tensor([0, 1]), torch.tensor([1]))


# -- offline PPO (ManiSkill objective) -----------------------------------------------------------
def _ppo_parts(seed=0):
    from tensordict.nn import NormalParamExtractor
    from torch import nn
    from torchrl.modules import ProbabilisticActor, TanhNormal

    torch.manual_seed(seed)
    net = TensorDictModule(nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()), in_keys=["observation"],
                           out_keys=["loc", "scale"])
    actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
    value = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    td = TensorDict({"observation": torch.randn(64, 3), "action": torch.rand(64, 2) * 1.8 - 0.9,
                     "value_target": torch.randn(64, 1), "task_id": torch.arange(64) % 2}, [64])
    td["action_log_prob"] = actor.get_dist(td).log_prob(td["action"]).detach()
    return actor, value, td


def test_offline_ppo_loss_values_weights_and_gradients():
    from torchrl_crit.objectives import OfflinePPOLoss

    actor, value, td = _ppo_parts()
    loss = OfflinePPOLoss(actor, value, lambda_bc=0.5, lambda_v=2.0, normalize_advantage=False)
    out = loss(td.clone())
    with torch.no_grad():
        advantage = (td["value_target"] - value(td.clone())["state_value"]).reshape(-1)
        log_prob = actor.get_dist(td.clone()).log_prob(td["action"]).reshape(-1)
    # pi == pi_old: ratio 1, the clipped surrogate is -mean(A)
    torch.testing.assert_close(out["loss_policy"], -advantage.mean())
    torch.testing.assert_close(out["loss_bc"], -0.5 * log_prob.mean())
    torch.testing.assert_close(out["loss_value"], 2.0 * advantage.pow(2).mean())
    # task weights [1, 0]: only task-0 transitions count (mean over all transitions)
    weighted_loss = OfflinePPOLoss(actor, value, lambda_bc=0.5, task_weights=torch.tensor([1.0, 0.0]),
                                   normalize_advantage=False)
    weighted = weighted_loss(td.clone())
    mask = (td["task_id"] == 0).float()
    torch.testing.assert_close(weighted["loss_policy"], -(mask * advantage).mean())
    torch.testing.assert_close(weighted["loss_bc"], -0.5 * (mask * log_prob).mean())
    # the ratio is clipped: after moving the policy far, the clip fraction is positive
    total = out["loss_policy"] + out["loss_bc"] + out["loss_value"]
    total.backward()
    assert all(p.grad is not None for p in [*actor.parameters(), *value.parameters()])
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn_like(p))
    moved = loss(td.clone())
    assert moved["ratio_clip_fraction"] > 0 and moved["kl_approx"] > 0
    # guards: a huge log-ratio is clamped (finite loss), a bad action costs at most c |A| (dual clip)
    far = td.clone()
    far["action_log_prob"] = far["action_log_prob"] - 1e4
    far_out = OfflinePPOLoss(actor, value, normalize_advantage=False)(far)
    assert torch.isfinite(far_out["loss_policy"])
    with torch.no_grad():
        advantage = (td["value_target"] - value(td.clone())["state_value"]).reshape(-1)
    bound = torch.where(advantage < 0, -3.0 * advantage, -0.8 * advantage)  # r -> inf: A<0 capped at 3|A|
    assert far_out["loss_policy"] <= bound.mean() + 1e-4
    with pytest.raises(ValueError, match="outside the 2 task weights"):
        bad = td.clone()
        bad["task_id"] = bad["task_id"] + 5
        weighted_loss(bad)


def test_task_weights_from_failures():
    from torchrl_crit.objectives import task_weights_from_failures

    w = task_weights_from_failures(torch.tensor([1, 1, 0, 1, 0, 0]), torch.tensor([0, 0, 0, 1, 1, 1]), 3)
    # f = (2/3, 1/3, unseen -> f_max): mean 1, ordered like the failure rates
    torch.testing.assert_close(w, torch.tensor([2 / 3, 1 / 3, 2 / 3]) * 3 / (5 / 3))
    torch.testing.assert_close(w.mean(), torch.tensor(1.0))
    assert torch.equal(task_weights_from_failures(torch.zeros(4), torch.tensor([0, 1, 0, 1]), 2), torch.ones(2))
