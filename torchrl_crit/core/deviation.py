r"""The one-deviation proposal: ``q`` at one step of each episode, ``P`` at the others.

Where a failure follows one rare perturbation (a large Go2 bump 5-8 steps before the fall), the
per-step proposal's weight :math:`W = \prod_t P(i_t) / q_t(i_t)` multiplies ~30 noisy ratios and
its variance explodes. The one-deviation proposal draws a slot :math:`s` uniformly among the first
``H`` draws of the episode, draws from :math:`q_s` at that step and from ``P`` everywhere else, and
weighs the episode by the mixture over the slot (the slot itself is not part of the weight):

.. math::

    Q(x) = \frac1H \sum_{s<H} Q_s(x), \qquad \frac{Q_s(x)}{P(x)} = r_s = \frac{q_s(i_s)}{P(i_s)}
    \ (s < T), \quad 1 \ (s \ge T),

.. math::

    W = \frac{P(x)}{Q(x)} = \Big(1 + \frac1H \sum_{t < \min(T, H)} (r_t - 1)\Big)^{-1},

with ``T`` the episode's number of draws and :math:`r_t` evaluated at *every* step, drawn from ``q``
or not (so ``q_t`` is scored at every step). ``q >= eps P`` bounds the weight by ``H / (eps min(T, H))``
(where the episode lasts ``H`` draws: ``1 / eps``) however many steps the episode has; a failure
caused by one large draw that ``q`` favours gets :math:`W \approx H P(i) / q(i)`, whichever step
carried it (this is the Rao-Blackwellised form of picking the slot: every step's draw counts).
:math:`W^{-1}` is a running sum, so ``log W`` is updated online:
:math:`W_t^{-1} = W_{t-1}^{-1} + (r_t - 1) / H`.

.. note::
    Checked unbiased through :class:`~torchrl_crit.envs.transforms.CriticalPerturbation` with a
    learned ``V`` on the ground-truth pendulum (studies/one_deviation/one_deviation_unbiasedness.py: -2.1% +- 2.2%
    over 300,000 episodes at mu = 1.8e-3, +0.2% / -0.2% +- 0.8% over 140,000 at mu = 4.7e-2). An
    earlier "6-11% low" reading came from runs whose replications shared env seeds (correlated, not
    four independent results). Its gain over Monte Carlo is modest where one perturbation seldom
    decides a failure (pendulum: relative variance ~130 vs Monte Carlo's ~570).

References:
    Owen & Zhou, "Safe and effective importance sampling", JASA 2000 (mixture / defensive IS).
    Veach & Guibas, "Optimally combining sampling techniques for Monte Carlo rendering",
    SIGGRAPH 1995 (the balance heuristic: weighing by the mixture density).
"""

from __future__ import annotations

import torch

from torchrl_crit.core.proposal import ProposalDraw, inverse_cdf_sample

__all__ = ["draw_deviation_slots", "one_deviation_log_weight", "sample_one_deviation"]


def draw_deviation_slots(rows: int, steps: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
    """The deviation slot of each of ``rows`` new episodes, uniform on ``0 .. steps - 1``.

    Args:
        rows: number of episodes.
        steps: ``H``, the number of draws the slot is chosen among (>= 1).
        generator: seeded generator.

    Returns:
        ``[rows]`` int64 slots.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an int >= 1 (the draws a deviation is chosen among), got {steps!r}")
    return torch.randint(steps, (int(rows),), generator=generator)


def sample_one_deviation(q: torch.Tensor, *, natural: torch.Tensor | None, deviate: torch.Tensor,
                         generator: torch.Generator | None = None) -> ProposalDraw:
    r"""One draw per row: from ``q`` where ``deviate``, from ``P`` elsewhere; ``log w`` of the draw under ``q``.

    .. math::

        i \sim q \ (\text{deviate}), \quad i \sim P \ (\text{otherwise}), \qquad \log w = \log P(i) - \log q(i)

    ``log w`` is returned for every row (it is :math:`-\log r` of :func:`one_deviation_log_weight`),
    whichever distribution the index came from.

    Args:
        q: proposal probabilities ``[N, K]`` (every entry ``> 0`` where ``P > 0``).
        natural: ``P`` over the last dim (``None``: uniform).
        deviate: ``[N]`` bool, the rows at their deviation slot.
        generator: seeded generator (one uniform per row).

    Returns:
        :class:`~torchrl_crit.core.proposal.ProposalDraw` of shape ``[N]``.
    """
    if q.ndim != 2 or q.shape[-1] == 0:
        raise ValueError(f"q must have shape [N, K] with K > 0, got {tuple(q.shape)}")
    rows, num_candidates = q.shape
    deviate = torch.as_tensor(deviate, dtype=torch.bool).reshape(-1)
    if deviate.numel() != rows:
        raise ValueError(f"deviate has {deviate.numel()} entries for {rows} rows of q")
    q64 = q.to(torch.float64)
    natural64 = (torch.full((num_candidates,), 1.0 / num_candidates, dtype=torch.float64) if natural is None
                 else torch.as_tensor(natural, dtype=torch.float64).reshape(-1))
    if natural64.numel() != num_candidates:
        raise ValueError(f"natural has {natural64.numel()} entries, q has K = {num_candidates} candidates")
    row_probs = torch.where(deviate[:, None], q64, natural64.expand_as(q64))  # each row: q or P
    index = inverse_cdf_sample(row_probs.cumsum(-1), generator=generator).squeeze(-1)
    log_q = q64.gather(-1, index[:, None]).squeeze(-1).log()
    return ProposalDraw(index, natural64[index].log() - log_q)  # log w = log P(i) - log q(i)


def one_deviation_log_weight(previous: torch.Tensor, log_step_weight: torch.Tensor, counted: torch.Tensor,
                             steps: int) -> torch.Tensor:
    r"""``log W`` after one more draw of the one-deviation mixture.

    .. math::

        W_t^{-1} = W_{t-1}^{-1} + \mathbb 1[t < H]\,(r_t - 1) / H, \qquad r_t = e^{-\log w_t}

    Args:
        previous: ``log W_{t-1}`` ``[N]`` (0 before the first draw).
        log_step_weight: ``log w_t = log P(i_t) - log q_t(i_t)`` of this draw ``[N]``.
        counted: ``[N]`` bool, whether this draw is among the first ``H`` (``t < H``).
        steps: ``H``.

    Returns:
        ``log W_t`` ``[N]`` float64.
    """
    previous = previous.to(torch.float64)
    ratio = torch.exp(-log_step_weight.to(torch.float64))  # r_t = q_t(i) / P(i)
    inverse = torch.exp(-previous) + torch.where(counted, (ratio - 1.0) / steps, torch.zeros_like(ratio))
    # 1 + sum_{t<n} (r_t - 1) / H = (H - n) / H + sum r_t / H > 0 (n <= H): clamp only a cancellation's rounding
    return -torch.log(inverse.clamp_min(torch.finfo(torch.float64).tiny))
