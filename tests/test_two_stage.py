"""Two-stage proposal: partition, exact weights, unbiasedness, transform integration."""

import math

import numpy as np
import pytest
import torch

from torchrl_crit import (
    CellPartition,
    CriticalityMLP,
    PerturbationSpace,
    ProposalConfig,
    TwoStageProposal,
    failure_rate,
    keys,
    make_criticality_model,
)


def test_grid_partition_blocks():
    space = PerturbationSpace.grid(10, dims=4)
    part = CellPartition.from_grid(space, cells_per_dim=[5, 5, 2, 2])
    assert part.members.shape == (100, 100)
    coords = space.candidates[part.members]  # [M, S, 4]
    # a cell is an axis-aligned block: its members span 2, 2, 5, 5 grid values per dim
    spans = [len(torch.unique(coords[7, :, d])) for d in range(4)]
    assert spans == [2, 2, 5, 5]
    torch.testing.assert_close(part.representatives_for(space.candidates), coords.mean(1))
    assert torch.equal(part.cell_of()[part.members[3]], torch.full((100,), 3))
    with pytest.raises(ValueError, match="divide"):
        CellPartition.from_grid(space, cells_per_dim=3)
    with pytest.raises(ValueError, match="exactly once"):
        CellPartition(torch.zeros(2, 2))


def _setup(kappa="identity", gate=None, guard=None, natural=None):
    torch.manual_seed(0)
    space = PerturbationSpace.grid(10, dims=2, natural=natural)
    part = CellPartition.from_grid(space, cells_per_dim=5)
    config = ProposalConfig(epsilon=0.1, kappa=kappa, beta=3.0 if kappa == "exp" else 1.0,
                            gate_threshold=gate, guard_threshold=guard)
    proposal = TwoStageProposal(space, part, config, cell_epsilon=0.2)
    model = CriticalityMLP(3 + 2, (16,)).eval()
    return space, part, proposal, model


@pytest.mark.parametrize("kappa,gate", [("identity", None), ("exp", 0.5)])
def test_logged_weight_is_exactly_p_over_q1_q2(kappa, gate):
    natural = torch.softmax(torch.randn(100, generator=torch.Generator().manual_seed(1), dtype=torch.float64), 0)
    space, part, proposal, model = _setup(kappa, gate, natural=natural)
    rep, full = proposal.scorers(model)
    states = torch.randn(64, 3)
    draw = proposal.draw(rep, full, states, generator=torch.Generator().manual_seed(2))
    # recompute both stages from the same scorer calls
    rep_scores = rep(states).double()
    q1 = proposal.q_cells(rep_scores)
    cell_scores = full.subset(states, part.members[draw.cell]).double()
    gate_open = rep_scores.amax(-1) > gate if gate is not None else None
    q2 = proposal.q_within(cell_scores, draw.cell, gate_open=gate_open)
    slot = (part.members[draw.cell] == draw.index[:, None]).float().argmax(1)
    log_q = q1.gather(1, draw.cell[:, None]).squeeze(1).log() + q2.gather(1, slot[:, None]).squeeze(1).log()
    expected = natural[draw.index].log() - log_q
    assert torch.equal(draw.log_step_weight, expected)
    # and q1 q2 is a proper distribution over all candidates with the eps1 eps2 P floor
    q = proposal.full_q(rep_scores, full(states).double())
    torch.testing.assert_close(q.sum(-1), torch.ones(64, dtype=torch.float64))
    assert (q >= 0.2 * 0.1 * natural * (1 - 1e-9)).all()
    torch.testing.assert_close(draw.log_q, q.gather(1, draw.index[:, None]).squeeze(1).log(), rtol=1e-5, atol=1e-5)


def test_two_stage_is_estimate_unbiased():
    """Synthetic problem with known mu: candidates in one corner fail w.p. 0.02."""
    space, part, proposal, model = _setup()
    with torch.no_grad():  # C high in the (+, +) corner of the perturbation square
        model.first_linear.weight.zero_()
        model.first_linear.bias.zero_()
        model.first_linear.weight[:, 3:] = 2.0
        model.head.weight.fill_(0.3)
        model.head.bias.fill_(-3.0)
    fail = ((space.candidates[:, 0] > 0.5) & (space.candidates[:, 1] > 0.5)).double() * 0.02
    mu = float(fail.mean())
    rep, full = proposal.scorers(model)
    reps, n = 1500, 400
    g = torch.Generator().manual_seed(3)
    draw = proposal.draw(rep, full, torch.zeros(reps * n, 3), generator=g)
    failed = torch.bernoulli(fail[draw.index], generator=g).reshape(reps, n)
    log_w = draw.log_step_weight.reshape(reps, n)
    rates = np.array([failure_rate(failed[r], log_w[r], n_boot=10).rate for r in range(reps)])
    sigma = rates.std(ddof=1) / math.sqrt(reps)
    assert abs(rates.mean() - mu) < 3 * sigma, (rates.mean(), mu, sigma)
    assert (draw.log_step_weight.exp() * fail[draw.index]).mean().item() == pytest.approx(mu, rel=0.05)


def test_guard_and_uniform_give_unit_weights():
    space, part, proposal, model = _setup(guard=1e-2)
    rep, full = proposal.scorers(model)
    low = torch.full((8,), math.log(1e-3), dtype=torch.float64)
    draw = proposal.draw(rep, full, torch.randn(8, 3), episode_log_weight=low)
    torch.testing.assert_close(draw.log_step_weight, torch.zeros(8, dtype=torch.float64))
    uniform = TwoStageProposal(space, part, ProposalConfig.uniform())
    draw = uniform.draw(rep, full, torch.randn(8, 3))
    torch.testing.assert_close(draw.log_step_weight, torch.zeros(8, dtype=torch.float64), atol=1e-12, rtol=0)


def test_transform_with_partition():
    pytest.importorskip("mujoco")
    from torchrl.envs import GymEnv, TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from torchrl_crit import ApplyPerturbation, CriticalPerturbation, MujocoBodyForce

    space = PerturbationSpace.grid(6, dims=3)
    part = CellPartition.from_grid(space, cells_per_dim=3)
    model = CriticalityMLP(11 + 3, (16,)).eval()
    env = TransformedEnv(GymEnv("Hopper-v5"), ApplyPerturbation(MujocoBodyForce("torso", scale=20.0), space))
    env.append_transform(CriticalPerturbation(space, model, partition=part, seed=0))
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    assert (td[keys.MAX_CRITICALITY] >= td[keys.CRITICALITY] - 1e-7).all()
    env.transform[-1].mode = "uniform"
    td = env.rollout(10, break_when_any_done=False)
    assert td[keys.LOG_STEP_WEIGHT].abs().max() < 1e-9


def test_go2_preset_two_stage_runs_on_10000_candidates():
    space = PerturbationSpace.grid(10, dims=4)
    part = CellPartition.from_grid(space, cells_per_dim=[5, 5, 2, 2])
    proposal = TwoStageProposal(space, part, ProposalConfig.go2())
    rep, full = proposal.scorers(make_criticality_model("go2").eval())
    draw = proposal.draw(rep, full, torch.randn(4, 52))
    assert draw.index.shape == (4,) and torch.isfinite(draw.log_step_weight).all()
