"""A failure critic ``Q(s, x, a)`` fitted by bootstrapping and a deterministic policy gradient through it, with a BC anchor."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.modules import TanhNormal
from torchrl.objectives import LossModule

from torchrl_crit.core.proposal.draws import _check_expectation_draws, draw_expectation_candidates

__all__ = ["FailureCriticBCLoss"]


class _InvertingGradient(torch.autograd.Function):
    r"""Value: the policy's scaled action ``a``; gradient to the pre-tanh ``loc``: the action's, inverted at the bounds.

    .. math::

        \frac{\partial \mathcal{L}}{\partial\, \mathrm{loc}} = \frac{\partial \mathcal{L}}{\partial a} \cdot
        \begin{cases} (1 - a) / 2 & \text{descent raises } a\ (\partial \mathcal{L} / \partial a < 0) \\
                       (1 + a) / 2 & \text{otherwise} \end{cases}

    instead of ``(1 - a^2)``, tanh's own derivative, which vanishes in both directions where
    ``|loc|`` is large (Hausknecht and Stone 2016, "Deep Reinforcement Learning in Parameterized
    Action Space", inverting gradients): a policy saturated at a bound is moved away from it at
    full rate and never pushed past it.
    """

    @staticmethod
    def forward(ctx, loc: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(action)
        return action.clone()

    @staticmethod
    def backward(ctx, grad_action: torch.Tensor) -> tuple[torch.Tensor, None]:
        (action,) = ctx.saved_tensors
        room = torch.where(grad_action < 0, 1 - action, 1 + action) / 2  # share of the range left in descent's direction
        return grad_action * room, None


class FailureCriticBCLoss(LossModule):
    r"""Deterministic policy gradient through a fitted failure critic, with a BC anchor (TD3+BC-style).

    The critic is the failure probability of a step *given its perturbation*,

    .. math::

        Q(s, x, a) = P(F = 1 \mid s_t = s, x_t = x, a_t = a;\ x_{>t} \sim P,\ a_{>t} = \bar\pi(s_{>t})),

    fitted by bootstrapping (fitted Q iteration against a hard-updated target network ``Q'``)

    .. math::

        \mathcal{L}_Q = \mathrm{BCE}\big(Q(s_t, x_t, a_t),\ y_t\big), \qquad
        y_t = 1[\text{fail}_t] \text{ if the step ends its episode, else }
        \textstyle\sum_{x'} P(x')\, Q'(s_{t+1}, x', \bar\pi(s_{t+1})),

    and the policy minimises the failure probability of its own deterministic action ``\bar\pi``
    near the policy finetuning starts from:

    .. math::

        \mathcal{L}_\pi = \lambda_q \frac{\mathbb{E}_s[U(s, \bar\pi(s))]}{\mathrm{sg}\,\mathbb{E}_s[U(s, \bar\pi(s))]}
            + \lambda_{bc}\, \mathbb{E}_s \lVert \bar\pi(s) - \bar\pi_0(s) \rVert^2, \qquad
        U(s, a) = \textstyle\sum_x P(x)\, Q(s, x, a).

    Because the sum over the next perturbation is taken under ``P`` exactly and ``x_t`` is an
    input, ``y_t`` is unbiased for ``Q`` whatever proposal drew the perturbations: guided episodes
    are used unweighted (no likelihood ratio), and their many failures are what the critic
    learns from. The normalisation by ``E[U]`` (TD3+BC's ``alpha / E|Q|``, Fujimoto and Gu 2021)
    makes the policy step independent of how rare failures are; states with a large ``U``
    dominate it (the critical states). Actions enter ``Q`` scaled to ``[-1, 1]``.

    Args:
        actor_network: a TorchRL ``ProbabilisticActor`` (its ``deterministic_sample`` is ``\bar\pi``).
        qvalue_network: ``[state, perturbation, action] -> logit`` (an ``nn.Module`` on tensors).
        candidates: ``[K, D]`` perturbations.
        natural: ``[K]`` their natural probabilities ``P``.

    Keyword Args:
        action_low / action_high: the action bounds (for the ``[-1, 1]`` scaling).
        state_keys: entries forming the critic's state, flattened in order.
        lambda_q: weight of the normalised failure term.
        lambda_bc: weight of the anchor to the starting policy's action.
        log_failure: minimise ``E[log U]`` instead (every state's relative reduction alike).
        normalize: divide the failure term by ``sg(E[U])`` (scale-free, TD3+BC's); ``False``
            keeps ``E[U]``, whose step shrinks with the evidence of failure (measured on the
            pendulum: the normalised step turns a critic fitted on a few failures' noise into a
            much worse policy, studies/evolve_effect/README.md).
        inverting_gradients: pass the policy term's action gradient to a TanhNormal actor's
            ``loc`` by inverting gradients (Hausknecht and Stone 2016) instead of through tanh,
            whose derivative vanishes where the starting policy saturates (``|loc| ~ 5`` puts it
            at ``1e-4``): there the policy cannot move, and a shared feature that moves other
            states drags the saturated ones along (measured on ``env=trip``, studies/evolve_effect/README.md).
        candidate_samples: estimate ``U`` from this many candidates per state, drawn from
            ``q = (1 - rho) P + rho / K`` and weighted ``P / q``
            (:func:`~torchrl_crit.core.proposal.draw_expectation_candidates`: unbiased for ``U``;
            the critic's BCE gradient is linear in its target, so its expected step is the exact
            one) instead of the exact sum over all ``K``; ``None``: the exact sum. For candidate
            sets too large to score per state (Go2: 10^4 bumps, 36 s per step exactly).
        candidate_uniform_share: ``rho``, the share of the draws spread uniformly over the
            candidates (keeps the rare ones ``P`` gives little mass in every handful of draws).

    Examples:
        >>> from torch import nn
        >>> from tensordict.nn import NormalParamExtractor
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = TensorDictModule(nn.Sequential(nn.Linear(2, 2), NormalParamExtractor()),
        ...                        in_keys=["observation"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> loss = FailureCriticBCLoss(actor, nn.Linear(2 + 1 + 1, 1), torch.tensor([[0.0], [1.0]]),
        ...                            torch.tensor([0.9, 0.1]), action_low=-1.0, action_high=1.0)
        >>> td = TensorDict({"observation": torch.randn(4, 2), "action": torch.zeros(4, 1),
        ...                  "perturbation": torch.zeros(4, 1), "start_action": torch.zeros(4, 1),
        ...                  ("next", "observation"): torch.randn(4, 2),
        ...                  ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool),
        ...                  ("next", "done"): torch.zeros(4, 1, dtype=torch.bool)}, [4])
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss_"))
        ['loss_policy', 'loss_qvalue']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``loss.set_keys(...)``.

        Attributes:
            action: the action taken. Defaults to ``"action"``.
            perturbation: the step's perturbation. Defaults to ``"perturbation"``.
            start_action: the starting policy's deterministic action (the anchor). Defaults to ``"start_action"``.
            terminated: the failure flag of the step. Defaults to ``("next", "terminated")``.
            done: the step ends its episode. Defaults to ``("next", "done")``.
        """

        action: NestedKey = "action"
        perturbation: NestedKey = "perturbation"
        start_action: NestedKey = "start_action"
        terminated: NestedKey = ("next", "terminated")
        done: NestedKey = ("next", "done")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, qvalue_network: torch.nn.Module, candidates: torch.Tensor,
                 natural: torch.Tensor, *, action_low: torch.Tensor | float, action_high: torch.Tensor | float,
                 state_keys: tuple[NestedKey, ...] = ("observation",), lambda_q: float = 1.0,
                 lambda_bc: float = 1.0, log_failure: bool = False, normalize: bool = True,
                 inverting_gradients: bool = False, candidate_samples: int | None = None,
                 candidate_uniform_share: float = 0.5) -> None:
        super().__init__()
        if min(lambda_q, lambda_bc) < 0:
            raise ValueError("lambda_q and lambda_bc must be >= 0")
        _check_expectation_draws(1 if candidate_samples is None else candidate_samples, candidate_uniform_share,
                                 samples_name="candidate_samples", share_name="candidate_uniform_share")
        self.candidate_samples = None if candidate_samples is None else int(candidate_samples)
        self.candidate_uniform_share = float(candidate_uniform_share)
        candidates = torch.as_tensor(candidates, dtype=torch.float32)
        natural = torch.as_tensor(natural, dtype=torch.float32).reshape(-1)
        if candidates.ndim != 2 or candidates.shape[0] != natural.numel():
            raise ValueError(f"candidates must be [K, D] with one natural probability each, got "
                             f"{tuple(candidates.shape)} and {natural.numel()} probabilities")
        self.actor_network = actor_network
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        self.register_buffer("candidates", candidates)
        self.register_buffer("natural", natural / natural.sum())
        self.register_buffer("action_low", torch.as_tensor(action_low, dtype=torch.float32).reshape(-1))
        self.register_buffer("action_high", torch.as_tensor(action_high, dtype=torch.float32).reshape(-1))
        self.state_keys = tuple(state_keys)
        self.lambda_q, self.lambda_bc = lambda_q, lambda_bc
        self.log_failure, self.normalize = log_failure, normalize
        self.inverting_gradients = inverting_gradients
        distribution = getattr(getattr(actor_network, "module", [None])[-1], "distribution_class", None)
        if inverting_gradients and distribution is not TanhNormal:
            raise ValueError("inverting_gradients=True reads the pre-tanh 'loc' of a TanhNormal ProbabilisticActor, got "
                             f"distribution {distribution}; use inverting_gradients=False")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """The critic's targets are built in :meth:`qvalue_loss`: nothing to forward."""

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        states = [*self.state_keys, *(unravel_key(("next", s)) for s in self.state_keys)]
        return [k.action, k.perturbation, k.start_action, k.terminated, k.done, *states]

    # -- helpers ----------------------------------------------------------------------------
    def _state(self, tensordict: TensorDictBase, prefix: tuple[str, ...] = ()) -> torch.Tensor:
        n = tensordict.numel()
        keys = [unravel_key((*prefix, s)) for s in self.state_keys]
        return torch.cat([tensordict.get(key).float().reshape(n, -1) for key in keys], -1)

    def _scaled(self, action: torch.Tensor) -> torch.Tensor:
        return 2 * (action - self.action_low) / (self.action_high - self.action_low) - 1  # bounds -> [-1, 1]

    def _policy_action(self, tensordict: TensorDictBase, prefix: tuple[str, ...] = (),
                       inverting: bool = False) -> torch.Tensor:
        """The actor's deterministic action, scaled to [-1, 1], at the (``next``) observation entries.

        ``inverting``: its gradient reaches the actor's ``loc`` by :class:`_InvertingGradient`.
        """
        source = tensordict.get(prefix[0]) if prefix else tensordict
        obs = source.select(*self.actor_network.in_keys, strict=False)
        params = self.actor_network.get_dist_params(obs.copy())
        action = self._scaled(self.actor_network.build_dist_from_params(params).deterministic_sample
                              .reshape(tensordict.numel(), -1))
        if not inverting:
            return action
        loc = params.get("loc").reshape(action.shape)
        return _InvertingGradient.apply(loc, action.detach())

    def _logits(self, params: TensorDictBase, state: torch.Tensor, perturbation: torch.Tensor,
                action: torch.Tensor) -> torch.Tensor:
        with params.to_module(self.qvalue_network, preserve_module_state=False):
            return self.qvalue_network(torch.cat([state, perturbation, action], -1)).squeeze(-1)

    def failure_value(self, params: TensorDictBase, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``U(s, a) = sum_x P(x) sigmoid(Q(s, x, a))`` for ``[N]`` states and actions.

        Where ``candidate_samples`` is set, estimated from that many weighted draws per state.
        """
        n, k = state.shape[0], self.candidates.shape[0]
        if self.candidate_samples is None:
            logits = self._logits(params, state.repeat_interleave(k, 0), self.candidates.repeat(n, 1),
                                  action.repeat_interleave(k, 0)).reshape(n, k)
            return torch.sigmoid(logits) @ self.natural  # U = sum_x P(x) Q(s, x, a)
        m = self.candidate_samples
        draws = draw_expectation_candidates(self.natural, n, m, uniform_share=self.candidate_uniform_share)
        logits = self._logits(params, state.repeat_interleave(m, 0), self.candidates[draws.index.reshape(-1)],
                              action.repeat_interleave(m, 0)).reshape(n, m)
        return (torch.sigmoid(logits) * draws.weight).mean(-1)  # U ~ (1/m) sum_j P/q(x_j) Q(s, x_j, a), x_j ~ q

    # -- named sub-losses, each (loss, metadata) -------------------------------------------
    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """BCE of ``Q(s_t, x_t, a_t)`` against the bootstrapped target ``y_t``."""
        k = self.tensor_keys
        failed = tensordict.get(k.terminated).reshape(-1).float()
        ended = tensordict.get(k.done).reshape(-1)
        with torch.no_grad():
            target = failed.clone()
            rows = torch.nonzero(~ended).reshape(-1)
            if rows.numel():
                nxt = tensordict[rows]
                target[rows] = self.failure_value(self.target_qvalue_network_params, self._state(nxt, ("next",)),
                                                  self._policy_action(nxt, ("next",)))
        logits = self._logits(self.qvalue_network_params, self._state(tensordict),
                              tensordict.get(k.perturbation).float().reshape(tensordict.numel(), -1),
                              self._scaled(tensordict.get(k.action).float().reshape(tensordict.numel(), -1)))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
        return loss, {"target_mean": target.mean(), "failures": failed.sum()}

    def policy_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``lambda_q E[U(s, pi(s))] / sg(E[U]) + lambda_bc E||pi(s) - pi_0(s)||^2`` (critic frozen)."""
        action = self._policy_action(tensordict, inverting=self.inverting_gradients)
        value = self.failure_value(self.qvalue_network_params.detach(), self._state(tensordict), action)
        anchor = self._scaled(tensordict.get(self.tensor_keys.start_action).float().reshape(action.shape))
        deviation = (action - anchor).pow(2).sum(-1)
        if self.log_failure:  # every state's relative reduction counts alike
            failure_term = value.clamp_min(1e-12).log().mean()
        elif self.normalize:
            failure_term = value.mean() / value.mean().detach().clamp_min(1e-12)
        else:  # the step grows with the evidence of failure: no data, no move
            failure_term = value.mean()
        loss = self.lambda_q * failure_term + self.lambda_bc * deviation.mean()
        return loss, {"failure_value": value.detach().mean(), "deviation": deviation.detach().mean()}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_qvalue`` and ``loss_policy`` plus metadata entries."""
        loss_q, meta_q = self.qvalue_loss(tensordict)
        loss_policy, meta_policy = self.policy_loss(tensordict)
        out = {"loss_qvalue": loss_q, "loss_policy": loss_policy}
        for name, value in {**meta_q, **meta_policy}.items():
            out[name] = torch.as_tensor(value).detach().float()
        return TensorDict(out, batch_size=[])
