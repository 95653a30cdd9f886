"""The one-deviation proposal: q at one step per episode, P elsewhere, weighed by the mixture over the step.

The shock chain: x in 0..L drifts down by one each step and jumps by a in {0, 1, 2, 6} under a natural
P that makes the 6-jump rare (5e-4); the episode fails on reaching L, which (from x >= 1) one 6-jump
does. Its exact failure value V(t, x, a) comes from dynamic programming, so unbiasedness and the
variance against Monte Carlo are checked against the exact rate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_crit import (
    ApplyPerturbation,
    CandidateScorer,
    CriticalityMLP,
    CriticalPerturbation,
    PerturbationSampler,
    PerturbationSpace,
    ProposalConfig,
    draw_deviation_slots,
    mixture_proposal,
    one_deviation_log_weight,
    sample_one_deviation,
)
from torchrl_crit.core.proposal import draw_uniform_natural
from torchrl_crit.core.two_stage import CellPartition, TwoStageProposal
from torchrl_crit.envs.appliers import PerturbationApplier

JUMPS = torch.tensor([0, 1, 2, 6])
NATURAL = torch.tensor([0.3, 0.6, 0.0995, 0.0005], dtype=torch.float64)
LEVEL, HORIZON, START = 6, 20, 0


def shock_chain_value() -> tuple[torch.Tensor, torch.Tensor]:
    """``V[t, x, a]`` and ``U[t, x]`` of the shock chain (t = draws already made)."""
    fail_at = torch.zeros(HORIZON + 1, LEVEL + 1, dtype=torch.float64)
    fail_at[:, LEVEL] = 1.0
    value = torch.zeros(HORIZON, LEVEL + 1, len(JUMPS), dtype=torch.float64)
    for t in range(HORIZON - 1, -1, -1):
        for x in range(LEVEL):
            value[t, x] = fail_at[t + 1, (x + JUMPS - 1).clamp(0, LEVEL)]
            fail_at[t, x] = (NATURAL * value[t, x]).sum()
        value[t, LEVEL] = 1.0
    return value, fail_at


def run_shock_chain(episodes: int, proposal: ProposalConfig, value: torch.Tensor, *, seed: int):
    """Episodes of the shock chain under the one-deviation proposal of ``value``: (failed, log W)."""
    gen = torch.Generator().manual_seed(seed)
    steps = proposal.deviation_steps
    x = torch.full((episodes,), START)
    failed = torch.zeros(episodes, dtype=torch.bool)
    log_w = torch.zeros(episodes, dtype=torch.float64)
    slot = draw_deviation_slots(episodes, steps, generator=gen)
    for t in range(HORIZON):
        q = proposal.proposal(value[t, x], natural=NATURAL)
        draw = sample_one_deviation(q, natural=NATURAL, deviate=slot == t, generator=gen)
        alive = ~failed  # a failed episode makes no more draws
        counted = torch.full((episodes,), t < steps)
        log_w = torch.where(alive, one_deviation_log_weight(log_w, draw.log_step_weight, counted, steps), log_w)
        x = torch.where(alive, (x + JUMPS[draw.index] - 1).clamp(0, LEVEL), x)
        failed |= x >= LEVEL
    return failed, log_w


def replication_z(proposal: ProposalConfig, value: torch.Tensor, mu: float, *, replications: int = 60,
                  episodes: int = 400) -> tuple[float, float]:
    """``(z, mean)`` of ``replications`` seeded shock-chain estimates against the exact ``mu``."""
    estimates = np.array([float((lambda f, w: (w.exp() * f).mean())(*run_shock_chain(episodes, proposal, value,
                                                                                      seed=seed)))
                          for seed in range(replications)])
    return (estimates.mean() - mu) / (estimates.std(ddof=1) / math.sqrt(replications)), float(estimates.mean())


def test_one_deviation_of_the_exact_value_is_unbiased_and_beats_monte_carlo():
    value, fail_at = shock_chain_value()
    mu = float(fail_at[0, START])
    assert 1e-3 < mu < 1e-2
    estimates = {}
    for kappa in ("value", "value_excess"):
        proposal = ProposalConfig(epsilon=0.05, kappa=kappa, deviation_steps=HORIZON)
        z, mean = replication_z(proposal, value, mu)
        assert abs(z) < 4, (kappa, mean, mu)
        failed, log_w = run_shock_chain(20000, proposal, value, seed=1000)
        per_episode = (log_w.exp() * failed).numpy()
        estimates[kappa] = per_episode.var() / mu**2
        assert float(log_w.exp().max()) <= 1.0 / 0.05 + 1e-9  # W <= H / (eps min(T, H)) = 1 / eps here
    monte_carlo = (1 - mu) / mu  # ~186 per episode
    # measured: 34 (value) and 13 (value_excess) per episode at seed 1000
    assert estimates["value_excess"] < monte_carlo / 8
    assert estimates["value_excess"] < estimates["value"]


def test_log_weight_is_the_mixture_over_the_deviation_step():
    gen = torch.Generator().manual_seed(0)
    steps, epsilon = 6, 0.1
    for draws in (1, 4, 6, 9):  # episodes shorter than, as long as and longer than H
        ratio = epsilon + torch.rand(50, draws, generator=gen, dtype=torch.float64) * 30  # r_t >= eps
        log_w = torch.zeros(50, dtype=torch.float64)
        for t in range(draws):
            log_w = one_deviation_log_weight(log_w, -ratio[:, t].log(), torch.full((50,), t < steps), steps)
        # Q / P = (1 / H) sum_s Q_s / P, with Q_s / P = r_s for a slot the episode reached, 1 otherwise
        slot_ratio = torch.ones(50, steps, dtype=torch.float64)
        slot_ratio[:, :min(draws, steps)] = ratio[:, :min(draws, steps)]
        torch.testing.assert_close(log_w, -slot_ratio.mean(-1).log())
        assert bool((log_w.exp() <= steps / (epsilon * min(draws, steps)) + 1e-9).all())


def test_sample_one_deviation_draws_q_where_deviating_and_p_elsewhere_chi_square():
    natural = torch.tensor([0.5, 0.3, 0.15, 0.05], dtype=torch.float64)
    q = torch.tensor([0.05, 0.05, 0.3, 0.6], dtype=torch.float64)
    rows = 20000
    deviate = torch.arange(rows) % 2 == 0
    draw = sample_one_deviation(q.expand(rows, -1), natural=natural, deviate=deviate,
                                generator=torch.Generator().manual_seed(0))
    for mask, expected in ((deviate, q), (~deviate, natural)):
        counts = torch.bincount(draw.index[mask], minlength=4).double()
        assert stats.chisquare(counts.numpy(), (expected * counts.sum()).numpy()).pvalue > 1e-3
    torch.testing.assert_close(draw.log_step_weight, natural.log()[draw.index] - q.log()[draw.index])
    with pytest.raises(ValueError, match="deviate has"):
        sample_one_deviation(q.expand(3, -1), natural=natural, deviate=torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="steps must be an int"):
        draw_deviation_slots(3, 0)


def assert_fused_draw_matches(scores: torch.Tensor, config: ProposalConfig) -> None:
    """The uniform-P hot path (:func:`draw_uniform_natural`) weighs each draw by ``config.proposal``'s ``q``."""
    rows, num_candidates = scores.shape
    fused = draw_uniform_natural(scores, config, episode_log_weight=torch.zeros(rows),
                                 generator=torch.Generator().manual_seed(3))
    q_rows = config.proposal(scores)
    torch.testing.assert_close(fused.log_step_weight,
                               -math.log(num_candidates) - q_rows.gather(-1, fused.index[:, None]).squeeze(-1).log())


def test_value_excess_kappa_shapes_by_the_excess_over_the_mean():
    scores = torch.tensor([[0.1, 0.2, 0.6], [0.3, 0.3, 0.3]])
    q = mixture_proposal(scores, epsilon=0.1, kappa="value_excess")
    # U = 0.3: excess (0, 0, 0.3) -> (0, 0, 1); a row without excess falls back to P
    torch.testing.assert_close(q, torch.tensor([[0.1 / 3, 0.1 / 3, 0.9 + 0.1 / 3], [1 / 3, 1 / 3, 1 / 3]],
                                               dtype=torch.float64))
    natural = torch.tensor([0.5, 0.25, 0.25], dtype=torch.float64)
    q = mixture_proposal(scores[:1], epsilon=0.2, kappa="value_excess", natural=natural)
    # U = 0.05 + 0.05 + 0.15 = 0.25: P (V - U)_+ = (0, 0, 0.0875) -> (0, 0, 1)
    torch.testing.assert_close(q, 0.8 * torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64) + 0.2 * natural)
    config = ProposalConfig(epsilon=0.1, kappa="value_excess")
    assert_fused_draw_matches(scores, config)



def test_excess_ratio_counts_only_candidates_above_rho_times_the_mean():
    scores = torch.tensor([[0.1, 0.2, 0.5, 0.4], [0.3, 0.3, 0.3, 0.3]])
    q = mixture_proposal(scores, epsilon=0.2, kappa="value_excess", excess_ratio=2.0)
    # U = 0.3: nothing reaches 2 U = 0.6 -> no excess: P (the plain excess would pick 0.5 and 0.4)
    torch.testing.assert_close(q, torch.full((2, 4), 0.25, dtype=torch.float64))
    scores = torch.tensor([[0.1, 0.2, 0.9, 0.4]])  # U = 0.4: (V - 1.5 U)_+ = (0, 0, 0.3, 0) -> (0, 0, 1, 0)
    q = mixture_proposal(scores, epsilon=0.2, kappa="value_excess", excess_ratio=1.5)
    torch.testing.assert_close(q, torch.tensor([[0.05, 0.05, 0.85, 0.05]], dtype=torch.float64))
    plain = mixture_proposal(scores, epsilon=0.2, kappa="value_excess")  # rho = 1: (0, 0, 0.5, 0) as well
    torch.testing.assert_close(plain, q)
    scores = torch.tensor([[0.1, 0.5, 0.9, 0.5]])  # U = 0.5: rho 1 -> (0, 0, 0.4, 0); rho 1.2 -> (0, 0, 0.3, 0)
    natural = torch.tensor([0.4, 0.3, 0.1, 0.2], dtype=torch.float64)  # U = 0.04 + 0.15 + 0.09 + 0.1 = 0.38
    q = mixture_proposal(scores, epsilon=0.1, kappa="value_excess", natural=natural, excess_ratio=1.25)
    # P (V - 0.475)_+ = (0, 0.3 * 0.025, 0.1 * 0.425, 0.2 * 0.025) = (0, 0.0075, 0.0425, 0.005) / 0.055
    shaped = torch.tensor([0.0, 0.0075, 0.0425, 0.005], dtype=torch.float64) / 0.055
    torch.testing.assert_close(q, (0.9 * shaped + 0.1 * natural)[None])
    config = ProposalConfig.one_deviation(5, excess_ratio=3.0)
    scores = torch.rand(6, 9, generator=torch.Generator().manual_seed(0))
    assert_fused_draw_matches(scores, config)
    for bad in (0.5, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="excess_ratio must be a finite number >= 1"):
            ProposalConfig(epsilon=0.1, kappa="value_excess", excess_ratio=bad)
    with pytest.raises(ValueError, match="only applies to kappa='value_excess'"):
        ProposalConfig(epsilon=0.1, kappa="value", excess_ratio=2.0)

def test_defensive_component_concrete_values_and_checks():
    natural = torch.tensor([0.97, 0.01, 0.01, 0.01], dtype=torch.float64)
    scores = torch.tensor([[0.01, 0.5, 0.01, 0.3]])
    q = mixture_proposal(scores, epsilon=0.1, kappa="value_excess", natural=natural, excess_ratio=2.0,
                         defensive_weight=0.3, defensive_temperature=0.5)
    # U = 0.0178, P (V - 2 U)_+ = (0, 0.004644, 0, 0.002644) -> shaped (0, 0.637, 0, 0.363);
    # P^0.5 = (0.985, 0.1, 0.1, 0.1) / 1.285; q = 0.6 shaped + 0.1 P + 0.3 P^0.5 / 1.285
    shaped = torch.tensor([0.0, 0.004644, 0.0, 0.002644], dtype=torch.float64) / 0.007288
    tempered = natural.sqrt() / natural.sqrt().sum()
    torch.testing.assert_close(q, (0.6 * shaped + 0.1 * natural + 0.3 * tempered)[None], atol=1e-6, rtol=0)
    torch.testing.assert_close(q, torch.tensor([[0.3270, 0.4067, 0.0243, 0.2420]], dtype=torch.float64),
                               atol=1e-4, rtol=0)
    assert bool((q >= 0.1 * natural + 0.3 * tempered - 1e-12).all())  # both floors hold
    # tau = 1: P_tau = P, so delta joins eps
    torch.testing.assert_close(
        mixture_proposal(scores, epsilon=0.1, kappa="value_excess", natural=natural, defensive_weight=0.3),
        mixture_proposal(scores, epsilon=0.4, kappa="value_excess", natural=natural))
    config = ProposalConfig.one_deviation(5, excess_ratio=1.5, defensive_weight=0.3, defensive_temperature=0.2)
    many = torch.rand(6, 9, generator=torch.Generator().manual_seed(0))
    assert_fused_draw_matches(many, config)  # uniform P: P_tau = P, same q
    for bad in (-0.1, 0.96, float("nan")):
        with pytest.raises(ValueError, match="defensive_weight must lie in"):
            ProposalConfig(epsilon=0.05, kappa="value_excess", defensive_weight=bad)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="defensive_temperature must lie in"):
            ProposalConfig(epsilon=0.05, kappa="value_excess", defensive_weight=0.2, defensive_temperature=bad)
    space = PerturbationSpace.grid(3, dims=1)
    with pytest.raises(ValueError, match="defensive_weight"):
        TwoStageProposal(space, CellPartition.from_grid(space, (1,)), ProposalConfig(epsilon=0.1,
                                                                                     defensive_weight=0.2))


def test_defensive_component_keeps_failures_the_value_underrates_weighed_low():
    """With ``V`` blind to the rare 6-jump on odd levels, those failures weigh ``~1 / eps`` without the
    defensive ``P_tau`` and ``~H P / (delta P_tau)`` with it; both stay unbiased (60 seeded replications)."""
    value, fail_at = shock_chain_value()
    mu = float(fail_at[0, START])
    blind = value.clone()
    odd = torch.arange(LEVEL + 1) % 2 == 1
    blind[:, odd, 3] = blind[:, odd, 1]  # on odd levels V takes the 6-jump for a harmless 0-step
    relative_variance = {}
    for delta in (0.0, 0.4):
        proposal = ProposalConfig.one_deviation(HORIZON, epsilon=0.05, defensive_weight=delta,
                                                defensive_temperature=0.1)
        z, mean = replication_z(proposal, blind, mu)
        assert abs(z) < 4, (delta, mean, mu)
        failed, log_w = run_shock_chain(20000, proposal, blind, seed=2000)
        relative_variance[delta] = float((log_w.exp() * failed).double().var()) / mu**2
    # measured at seed 2000: 87 without, 34 with (Monte Carlo ~186)
    assert relative_variance[0.4] < relative_variance[0.0] / 2, relative_variance


def test_one_deviation_config_and_sampler_checks():
    for bad in (0, 2.5, True, -3):
        with pytest.raises(ValueError, match="deviation_steps"):
            ProposalConfig(epsilon=0.1, kappa="value_excess", deviation_steps=bad)
    with pytest.raises(ValueError, match="guard_threshold"):
        ProposalConfig(epsilon=0.1, deviation_steps=5, guard_threshold=0.01)
    config = ProposalConfig.one_deviation(7)
    assert (config.kappa, config.epsilon, config.gate_ratio, config.deviation_steps) == ("value_excess", 0.05, None, 7)
    space = PerturbationSpace.grid(3, dims=1)
    with pytest.raises(ValueError, match="single-stage"):
        TwoStageProposal(space, CellPartition.from_grid(space, (1,)), config)
    sampler = PerturbationSampler(space, CriticalityMLP(2 + 1, (8,)))
    state = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="deviation_steps set"):
        sampler.draw_one_deviation(state, ProposalConfig(epsilon=0.1), draw_step=torch.zeros(4, dtype=torch.long),
                                   deviation_step=torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="criticality model"):
        PerturbationSampler(space, None).draw_one_deviation(state, config, draw_step=torch.zeros(4, dtype=torch.long),
                                                            deviation_step=torch.zeros(4, dtype=torch.long))
    draw = sampler.draw_one_deviation(state, config, draw_step=torch.tensor([0, 1, 7, 8]),
                                      deviation_step=torch.tensor([0, 0, 7, 3]),
                                      generator=torch.Generator().manual_seed(0))
    ratio = torch.exp(-draw.log_step_weight)  # a first draw: W^{-1} = 1 + (r - 1) / H where t < H
    expected = torch.where(torch.tensor([0, 1, 7, 8]) < 7, -torch.log(1 + (ratio - 1) / 7), torch.zeros(4,
                                                                                                   dtype=torch.float64))
    torch.testing.assert_close(draw.episode_log_weight, expected)


class _ExactShockValue(CandidateScorer):
    """The shock chain's exact ``V(t, x, a)`` as a candidate scorer (state ``[x, t]``)."""

    def __init__(self) -> None:
        torch.nn.Module.__init__(self)
        self.value = shock_chain_value()[0].float()

    @property
    def num_candidates(self) -> int:
        return len(JUMPS)

    @property
    def state_dim(self) -> int:
        return 2

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        x, t = states[:, 0].long().clamp(0, LEVEL), states[:, 1].long().clamp(0, HORIZON - 1)
        return self.value[t, x]


class _JumpApplier(PerturbationApplier):
    def apply(self, env, tensordict, perturbation):
        env.jump = perturbation.reshape(-1).round().long()
        return tensordict

    def clear(self, env) -> None:
        env.jump = torch.zeros(env.batch_size[0], dtype=torch.long)


class _ShockChainEnv(EnvBase):
    """The shock chain as a batched TorchRL env with partial resets (the jump comes from ``ApplyPerturbation``)."""

    def __init__(self, num_envs: int) -> None:
        super().__init__(batch_size=torch.Size([num_envs]))
        self.observation_spec = Composite(observation=Unbounded(shape=(num_envs, 2)), shape=(num_envs,))
        self.action_spec = Unbounded(shape=(num_envs, 1))
        self.reward_spec = Unbounded(shape=(num_envs, 1))
        self.x = torch.full((num_envs,), START)
        self.t = torch.zeros(num_envs, dtype=torch.long)
        self.jump = torch.zeros(num_envs, dtype=torch.long)

    def _observation(self) -> torch.Tensor:
        return torch.stack([self.x.float(), self.t.float()], -1)

    def _reset(self, tensordict):
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask.reshape(-1)
        self.x = torch.where(mask, torch.full_like(self.x, START), self.x)
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        flags = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({"observation": self._observation(), "done": flags, "terminated": flags.clone(),
                           "truncated": flags.clone()}, self.batch_size)

    def _step(self, tensordict):
        self.x = (self.x + self.jump - 1).clamp(0, LEVEL)
        self.t = self.t + 1
        terminated = (self.x >= LEVEL)[:, None]
        truncated = (self.t >= HORIZON)[:, None] & ~terminated
        return TensorDict({"observation": self._observation(), "reward": torch.zeros(*self.batch_size, 1),
                           "done": terminated | truncated, "terminated": terminated, "truncated": truncated},
                          self.batch_size)

    def _set_seed(self, seed) -> None:
        pass


@pytest.mark.parametrize("proposal", [ProposalConfig.one_deviation(HORIZON),
                                      ProposalConfig.one_deviation(HORIZON, excess_ratio=1.5, defensive_weight=0.3,
                                                                   defensive_temperature=0.2)],
                         ids=["plain", "defensive"])
def test_one_deviation_through_the_transform_is_unbiased_on_the_exact_shock_chain(proposal):
    """CriticalPerturbation + ApplyPerturbation + partial resets + run_episodes, against the exact rate."""
    from torchrl.envs import TransformedEnv

    from torchrl_crit.evaluate.evaluator import run_episodes

    _, fail_at = shock_chain_value()
    mu = float(fail_at[0, START])
    space = PerturbationSpace(JUMPS.float()[:, None], natural=NATURAL)
    estimates = []
    for rep in range(120):  # 60,000 episodes: measured -0.45% (z = -0.75) at 350,000, +0.4% at 150,000
        env = TransformedEnv(TransformedEnv(_ShockChainEnv(500), ApplyPerturbation(_JumpApplier(), space)),
                             CriticalPerturbation(space, _ExactShockValue(), proposal=proposal, seed=rep))
        episodes = run_episodes(env, lambda td: td.set("action", torch.zeros(*td.batch_size, 1)),
                                max_steps=HORIZON + 5)
        estimates.append(float((episodes.log_weight.exp() * episodes.failed).mean()))
    estimates = np.asarray(estimates)
    z = (estimates.mean() - mu) / (estimates.std(ddof=1) / math.sqrt(len(estimates)))
    assert abs(z) < 4, (estimates.mean(), mu)
