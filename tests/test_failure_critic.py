"""FailureCriticBCLoss: keys, targets, gradients, unbiasedness under a proposal, and that it moves a policy."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import HardUpdate

from torchrl_crit.objectives import FailureCriticBCLoss

CANDIDATES = torch.tensor([[0.0], [1.0]])  # x = 1 is the dangerous perturbation


def _actor(obs_dim=1, zero=True):
    mlp = MLP(in_features=obs_dim, out_features=2, num_cells=[16], activation_class=nn.Tanh)
    if zero:
        with torch.no_grad():
            mlp[-1].weight.zero_()
            mlp[-1].bias.zero_()
    net = TensorDictModule(nn.Sequential(mlp, NormalParamExtractor()), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal,
                              distribution_kwargs={"low": torch.tensor([-1.0]), "high": torch.tensor([1.0])})


def _loss(natural=(0.5, 0.5), lambda_bc=0.0, obs_dim=1, **kwargs):
    torch.manual_seed(0)
    actor = _actor(obs_dim)
    q = MLP(in_features=obs_dim + 1 + 1, out_features=1, num_cells=[32, 32], activation_class=nn.Tanh)
    return actor, FailureCriticBCLoss(actor, q, CANDIDATES, torch.tensor(natural), action_low=-1.0, action_high=1.0,
                                      lambda_bc=lambda_bc, **kwargs)


def _bandit(n, generator, natural=0.5):
    """One-step episodes: failure iff x = 1 and a > 0 (x ~ Bernoulli(natural), a ~ U(-1, 1))."""
    x = (torch.rand(n, 1, generator=generator) < natural).float()
    a = torch.rand(n, 1, generator=generator) * 2 - 1
    failed = (x > 0.5) & (a > 0)
    return TensorDict({"observation": torch.zeros(n, 1), "action": a, "perturbation": x,
                       "start_action": torch.zeros(n, 1), ("next", "observation"): torch.zeros(n, 1),
                       ("next", "terminated"): failed, ("next", "done"): torch.ones(n, 1, dtype=torch.bool)}, [n])


def test_keys_are_declared_once_and_can_be_renamed():
    _, loss = _loss()
    assert "perturbation" in loss.in_keys and ("next", "observation") in loss.in_keys
    loss.set_keys(perturbation="push")
    assert "push" in loss.in_keys and "perturbation" not in loss.in_keys
    td = _bandit(8, torch.Generator().manual_seed(0)).rename_key_("perturbation", "push")
    assert set(loss(td).keys()) >= {"loss_qvalue", "loss_policy"}


def test_bad_candidates_and_weights_are_rejected():
    actor = _actor()
    q = nn.Linear(3, 1)
    with pytest.raises(ValueError, match="one natural probability each"):
        FailureCriticBCLoss(actor, q, CANDIDATES, torch.tensor([1.0]), action_low=-1.0, action_high=1.0)
    with pytest.raises(ValueError, match=">= 0"):
        FailureCriticBCLoss(actor, q, CANDIDATES, torch.tensor([0.5, 0.5]), action_low=-1.0, action_high=1.0,
                            lambda_bc=-1.0)


def test_each_sub_loss_moves_only_its_own_network():
    actor, loss = _loss(lambda_bc=1.0)
    td = _bandit(16, torch.Generator().manual_seed(1))
    td["next", "done"][:8] = False  # some steps bootstrap from the target network
    q_loss, _ = loss.qvalue_loss(td)
    q_loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in actor.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.qvalue_network_params.values(True, True))
    for p in loss.parameters():
        p.grad = None
    policy_loss, meta = loss.policy_loss(td)
    policy_loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in loss.qvalue_network_params.values(True, True))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert meta["deviation"] == pytest.approx(0.0, abs=1e-6)  # the actor starts at the anchor


def test_targets_are_outcomes_at_episode_ends_and_the_p_weighted_next_value_elsewhere():
    _, loss = _loss(natural=(0.8, 0.2))
    td = _bandit(6, torch.Generator().manual_seed(2))
    td["next", "done"][:3] = False
    td["next", "terminated"][:3] = False
    with torch.no_grad():
        _, meta = loss.qvalue_loss(td)
        nxt = td[:3]
        state = nxt["next", "observation"]
        action = loss._policy_action(nxt, ("next",))
        values = []
        for x, p in zip(CANDIDATES, (0.8, 0.2), strict=True):
            inp = torch.cat([state, x.expand(3, 1), action], -1)
            with loss.target_qvalue_network_params.to_module(loss.qvalue_network, preserve_module_state=False):
                values.append(p * torch.sigmoid(loss.qvalue_network(inp)).squeeze(-1))
        expected = torch.cat([sum(values), td["next", "terminated"][3:].float().reshape(-1)])
    assert meta["target_mean"] == pytest.approx(float(expected.mean()), rel=1e-5)


def _train(loss, make_batch, steps, *, warmup, lr=3e-3, interval=20):
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    updater = HardUpdate(loss, value_network_update_interval=interval)
    for step in range(steps):
        out = loss(make_batch())
        total = out["loss_qvalue"] + (out["loss_policy"] if step >= warmup else 0)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        updater.step()


def test_the_policy_moves_away_from_the_failing_actions():
    """Bandit: failure iff x = 1 and a > 0; the deterministic action starts at 0 and must go negative."""
    actor, loss = _loss(lambda_bc=0.01)
    generator = torch.Generator().manual_seed(3)
    _train(loss, lambda: _bandit(256, generator), 600, warmup=300)
    with torch.no_grad():
        action = actor.get_dist(TensorDict({"observation": torch.zeros(1, 1)}, [1])).deterministic_sample
        u_neg = loss.failure_value(loss.qvalue_network_params, torch.zeros(1, 1), torch.tensor([[-0.5]]))
        u_pos = loss.failure_value(loss.qvalue_network_params, torch.zeros(1, 1), torch.tensor([[0.5]]))
    assert float(action) < -0.3
    assert float(u_pos) == pytest.approx(0.5, abs=0.1) and float(u_neg) < 0.05  # P(x = 1) = 0.5 for a > 0


def test_bootstrapped_value_is_unbiased_under_a_proposal():
    """Two steps, the perturbations drawn from q(1) = 0.8 while P(1) = 0.2: U(s_0) must be P's value.

    The state is [time]; a step with x = 1 moves the state to 'wounded' (obs 1), and a wounded
    pendulum fails at the second step when x = 1 again. Under P the failure probability from
    the start is P(1)^2 = 0.04 (under q it would be 0.64); actions play no role (lambda_bc large).
    """
    actor, loss = _loss(natural=(0.8, 0.2), obs_dim=2, lambda_bc=100.0)
    generator = torch.Generator().manual_seed(4)

    def batch(n=256):
        x1 = (torch.rand(n, 1, generator=generator) < 0.8).float()
        x2 = (torch.rand(n, 1, generator=generator) < 0.8).float()
        first = TensorDict({"observation": torch.cat([torch.zeros(n, 1), torch.zeros(n, 1)], -1),
                            "action": torch.rand(n, 1, generator=generator) * 2 - 1, "perturbation": x1,
                            "start_action": torch.zeros(n, 1),
                            ("next", "observation"): torch.cat([torch.ones(n, 1), x1], -1),
                            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
                            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        second = TensorDict({"observation": torch.cat([torch.ones(n, 1), x1], -1),
                             "action": torch.rand(n, 1, generator=generator) * 2 - 1, "perturbation": x2,
                             "start_action": torch.zeros(n, 1),
                             ("next", "observation"): torch.cat([2 * torch.ones(n, 1), x1], -1),
                             ("next", "terminated"): (x1 > 0.5) & (x2 > 0.5),
                             ("next", "done"): torch.ones(n, 1, dtype=torch.bool)}, [n])
        return torch.cat([first, second])

    _train(loss, batch, 800, warmup=10_000)
    with torch.no_grad():
        start = loss.failure_value(loss.qvalue_network_params, torch.zeros(1, 2), torch.zeros(1, 1))
        wounded = loss.failure_value(loss.qvalue_network_params, torch.tensor([[1.0, 1.0]]), torch.zeros(1, 1))
    assert float(wounded) == pytest.approx(0.2, abs=0.03)
    assert float(start) == pytest.approx(0.04, abs=0.015)


def test_inverting_gradients_scale_by_the_room_left_in_descents_direction():
    """Concrete values: at a = 0.9 a step that raises a gets (1 - a) / 2 = 0.05 of the gradient, one that lowers it 0.95."""
    from torchrl_crit.objectives.failure_critic import _InvertingGradient

    loc = torch.tensor([3.0, 3.0, -3.0], requires_grad=True)
    action = torch.tensor([0.9, 0.9, -0.9])
    out = _InvertingGradient.apply(loc, action)
    assert torch.equal(out.detach(), action)
    (out * torch.tensor([-1.0, 1.0, 1.0])).sum().backward()  # dL/da: raise a, lower a, lower a (at -0.9)
    assert torch.allclose(loc.grad, torch.tensor([-0.05, 0.95, 0.05]))


def test_a_policy_saturated_at_the_failing_bound_gets_its_full_step_only_with_inverting_gradients():
    """The policy term's gradient on the actor's last bias at a start saturated at a = +1 (loc = 5) where a > 0 fails:
    through tanh it is tanh'(5) = 1.8e-4 of the action gradient, with inverting gradients (1 + a) / 2 ~ 1 of it."""
    grads = {}
    for inverting in (False, True):
        torch.manual_seed(0)
        actor = _actor()
        with torch.no_grad():
            actor.module[0].module[0][-1].bias.copy_(torch.tensor([5.0, 0.0]))
        q = nn.Linear(3, 1)
        with torch.no_grad():  # Q's logit rises with the action: U falls as a falls
            q.weight.copy_(torch.tensor([[0.0, 0.0, 4.0]]))
            q.bias.zero_()
        loss = FailureCriticBCLoss(actor, q, CANDIDATES, torch.tensor([0.5, 0.5]), action_low=-1.0, action_high=1.0,
                                   lambda_bc=0.0, normalize=False, inverting_gradients=inverting)
        td = _bandit(16, torch.Generator().manual_seed(0))
        loss.policy_loss(td)[0].backward()
        grads[inverting] = float(actor.module[0].module[0][-1].bias.grad[0])
    # dU/da at a = tanh(5): sigmoid'(4 a) * 4 for both candidates (Q ignores x), the same in both runs
    a = torch.tanh(torch.tensor(5.0))
    du_da = float(torch.sigmoid(4 * a) * (1 - torch.sigmoid(4 * a)) * 4)
    assert grads[False] == pytest.approx(du_da * float(1 - a**2), rel=1e-3)
    assert grads[True] == pytest.approx(du_da * float((1 + a) / 2), rel=1e-3)
    assert grads[True] / grads[False] > 5000


def test_inverting_gradients_need_a_tanh_normal_actor():
    from torch.distributions import Normal

    net = TensorDictModule(nn.Sequential(nn.Linear(1, 2), NormalParamExtractor()), in_keys=["observation"],
                           out_keys=["loc", "scale"])
    actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=Normal)
    with pytest.raises(ValueError, match="TanhNormal ProbabilisticActor"):
        FailureCriticBCLoss(actor, nn.Linear(3, 1), CANDIDATES, torch.tensor([0.5, 0.5]), action_low=-1.0,
                            action_high=1.0, inverting_gradients=True)


class _Critic(nn.Module):
    """A fixed logit on ``[state, x, a]``: smooth (``2 x + a - 3``) or only the last candidate dangerous."""

    def __init__(self, rare: bool):
        super().__init__()
        self.rare = rare
        self.scale = nn.Parameter(torch.tensor(1.0))

    def forward(self, inputs):
        x, a = inputs[:, 1:2], inputs[:, 2:3]
        logit = torch.where(x > 0.99, 3.0, -6.0) if self.rare else 2 * x + a - 3
        return self.scale * logit


def test_sampled_candidates_estimate_the_failure_value_without_bias():
    """``candidate_samples=4`` over 4,000 replications: the mean U within 4 standard errors of the exact sum at rho 0
    and 0.5; where only a candidate of P 0.002 fails (Go2's rare tall bump), the uniform share halves the spread."""
    candidates = torch.linspace(-1, 1, 50)[:, None]
    natural = torch.full((50,), 0.998 / 49)
    natural[-1] = 0.002
    state, action = torch.zeros(4000, 1), torch.full((4000, 1), 0.3)
    spread = {}
    for rare in (False, True):
        exact = FailureCriticBCLoss(_actor(), _Critic(rare), candidates, natural, action_low=-1.0, action_high=1.0)
        with torch.no_grad():
            truth = float(exact.failure_value(exact.qvalue_network_params, state[:1], action[:1]))
        for share in (0.0, 0.5):
            torch.manual_seed(0)
            sampled = FailureCriticBCLoss(_actor(), _Critic(rare), candidates, natural, action_low=-1.0,
                                          action_high=1.0, candidate_samples=4, candidate_uniform_share=share)
            with torch.no_grad():
                estimates = sampled.failure_value(sampled.qvalue_network_params, state, action)
            standard_error = float(estimates.std()) / 4000 ** 0.5
            assert abs(float(estimates.mean()) - truth) < 4 * standard_error, (rare, share, float(estimates.mean()), truth)
            spread[rare, share] = float(estimates.std())
    assert spread[True, 0.5] < 0.5 * spread[True, 0.0], spread


def test_bad_candidate_samples_are_refused_with_the_way_out():
    for bad, match in ((0, "candidate_samples must be a whole number >= 1"), (2.5, "candidate_samples"),
                       (True, "candidate_samples")):
        with pytest.raises(ValueError, match=match):
            _loss(candidate_samples=bad)
    with pytest.raises(ValueError, match=r"candidate_uniform_share must be in \[0, 1\)"):
        _loss(candidate_samples=4, candidate_uniform_share=1.0)


def test_the_step_benchmark_times_the_exact_sum_and_the_draws(tmp_path):
    """benchmarks/failure_critic_step.py at tiny scale on the pendulum: the loop's own objective, one timed step each."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "step.json"
    cmd = [sys.executable, "benchmarks/failure_critic_step.py", "--recipe", "pendulum", "--samples", "4", "--steps", "1",
           "--exact-steps", "1", "--batch-size", "8", "--out", str(out), "env=trip"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert [(r["candidate_samples"], r["candidates_per_state"], r["steps"]) for r in rows] == [(None, 121, 1), (4, 4, 1)]
    assert all(r["seconds_per_step"] > 0 for r in rows) and "| exact | 121 |" in result.stdout
