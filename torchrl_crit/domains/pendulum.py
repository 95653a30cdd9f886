r"""A ground-truth domain: a batched, pure-torch inverted pendulum whose failure rate is cheap to know.

An inverted pendulum (angle ``theta`` from upright, rate ``omega``) is held by a saturating PD
controller plus a residual policy, and perturbed every step by one candidate of an
``11 x 11`` grid: a push ``x in [-1, 1]`` (angular acceleration ``push_scale * x``) and a motor
weakness ``d in [0, 1]`` (the torque limit shrinks to ``max_torque * (1 - weakness * d)``).

.. math::

    u &= \mathrm{clip}(-k_p \theta - k_d \omega + r\, a,\; \pm \tau_{\max} (1 - w d)) \\
    \omega' &= \omega + \Delta t\, (g \sin\theta + u + s\, x), \qquad \theta' = \theta + \Delta t\, \omega'

An episode fails when ``|theta| > fail_angle`` within ``horizon`` steps. The natural distribution
is a product of tilted marginals ``P(x) \propto e^{-tail |x|}``, ``P(d) \propto e^{-tail\, d}``:

- ``tail`` large (default 8): the **decisive** regime of Go2 and the paper: large pushes and weak
  motors are rare, and one of them fails the policy only in a vulnerable state;
- ``tail = 0``: the **accumulating** regime: uniform pushes, failures from many small pushes adding up.

With ``trip_steps = K > 0`` the motor has an overcurrent protection, a second failure mode: a
motor driven at its limit for ``K`` consecutive steps trips, and the episode fails. The policy
and the criticality model then observe the saturation streak (``observation`` gains a third
entry, ``streak / K``). Failures other than falls then come from states that only the rarer push
sequences reach (a long saturated recovery), and avoiding them takes an action that the fall
geometry does not suggest (easing off the torque for a step): the ``env=trip`` recipe.

The failure rate is set by ``push_scale`` (:func:`find_push_scale` finds the scale of a target
rate); :func:`monte_carlo_failure_rate` runs the dynamics without TorchRL on ``2^20`` episodes
per batch, so a truth over ``10^7`` episodes takes seconds. The TorchRL env (:class:`PendulumEnv`,
``batch_size [N]``, one tensor op per step for all episodes) runs the very same step function.

The criticality input is ``[theta, omega, time_left, push, weakness]``: the failure value
``V(s, a)`` of a fixed horizon depends on the steps left.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.domains.base import PerturbationDomain

__all__ = [
    "PendulumConfig",
    "PendulumDomain",
    "PendulumEnv",
    "PendulumPush",
    "find_push_scale",
    "linear_residual",
    "monte_carlo_failure_rate",
    "monte_carlo_outcomes",
    "pendulum_natural",
    "pendulum_step",
]

#: Observation entries of :class:`PendulumEnv` read by the criticality model.
TIME_LEFT = "time_left"


@dataclass
class PendulumConfig:
    """Settings of the ground-truth pendulum (defaults: the decisive regime, baseline mu ~ 1e-4).

    Args:
        push_scale: angular acceleration (rad/s^2) of a unit push; sets the failure rate.
        tail: tilt of the natural marginals, ``P(x) ~ exp(-tail |x|)`` (0: uniform, accumulating).
        points_per_dim: grid points per axis (11 -> 121 candidates).
        horizon: policy steps per episode; reaching it is a success.
        dt: step length (s).
        gravity: ``g / l`` (1/s^2).
        kp / kd: PD gains of the stabilising controller.
        max_torque: torque limit of a healthy motor (rad/s^2).
        weakness: share of the torque limit lost at ``d = 1``.
        residual_scale: torque of a unit residual action.
        fail_angle: ``|theta|`` beyond which the episode fails.
        init_angle: range of ``|theta_0|`` (random sign), ``omega_0 = 0``.
        trip_steps: consecutive saturated steps (``|u| >= limit`` before the clip) after which the
            motor's overcurrent protection trips and the episode fails; 0: no protection.
    """

    push_scale: float = 30.0
    tail: float = 8.0
    points_per_dim: int = 11
    horizon: int = 40
    dt: float = 0.05
    gravity: float = 9.81
    kp: float = 20.0
    kd: float = 4.0
    max_torque: float = 6.0
    weakness: float = 0.8
    residual_scale: float = 2.0
    fail_angle: float = 0.8
    init_angle: tuple[float, float] = (0.08, 0.12)
    trip_steps: int = 0

    def __post_init__(self) -> None:
        self.init_angle = tuple(float(v) for v in self.init_angle)
        if int(self.trip_steps) != self.trip_steps or self.trip_steps < 0:
            raise ValueError(f"trip_steps must be a whole number >= 0 (0: no overcurrent protection), got {self.trip_steps}")
        self.trip_steps = int(self.trip_steps)
        if self.push_scale < 0 or self.tail < 0:
            raise ValueError(f"push_scale and tail must be >= 0, got {self.push_scale} and {self.tail}")
        if self.points_per_dim < 2 or self.horizon < 1 or self.dt <= 0:
            raise ValueError("points_per_dim must be >= 2, horizon >= 1 and dt > 0")
        if not 0.0 <= self.weakness < 1.0:
            raise ValueError(f"weakness must lie in [0, 1) (a motor that keeps some torque), got {self.weakness}")
        low, high = self.init_angle
        if not 0.0 <= low <= high < self.fail_angle:
            raise ValueError(f"init_angle must satisfy 0 <= low <= high < fail_angle, got {self.init_angle}")

    @property
    def observation_dim(self) -> int:
        """``[theta, omega]``, plus ``streak / trip_steps`` where the motor can trip."""
        return 3 if self.trip_steps else 2


def pendulum_natural(config: PendulumConfig) -> PerturbationSpace:
    """The ``points_per_dim^2`` candidates ``[push, weakness]`` with the tilted natural ``P``."""
    n = config.points_per_dim
    push = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
    weak = torch.linspace(0.0, 1.0, n, dtype=torch.float64)
    p_push = torch.softmax(-config.tail * push.abs(), 0)  # P(x) ~ exp(-tail |x|)
    p_weak = torch.softmax(-config.tail * weak, 0)  # P(d) ~ exp(-tail d)
    natural = (p_push[:, None] * p_weak[None, :]).reshape(-1)  # independent marginals, push-major
    candidates = torch.stack(torch.meshgrid(push, weak, indexing="ij"), -1).reshape(-1, 2).float()
    return PerturbationSpace(candidates, natural=natural / natural.sum(), grid_shape=(n, n))


def pendulum_step(
    theta: torch.Tensor, omega: torch.Tensor, action: torch.Tensor, perturbation: torch.Tensor, config: PendulumConfig,
    *, return_saturated: bool = False,
) -> tuple[torch.Tensor, ...]:
    """One step of every pendulum: ``[N]`` angles and rates, ``[N]`` actions, ``[N, 2]`` perturbations.

    Returns ``(theta', omega')``, and with ``return_saturated`` also whether each motor was driven
    at its limit (``|u| >= limit`` before the clip; what the overcurrent protection counts).
    """
    limit = config.max_torque * (1.0 - config.weakness * perturbation[..., 1])
    demanded = -config.kp * theta - config.kd * omega + config.residual_scale * action
    torque = torch.maximum(torch.minimum(demanded, limit), -limit)
    omega = omega + config.dt * (config.gravity * torch.sin(theta) + torque + config.push_scale * perturbation[..., 0])
    if return_saturated:
        return theta + config.dt * omega, omega, demanded.abs() >= limit
    return theta + config.dt * omega, omega


def _observation(theta: torch.Tensor, omega: torch.Tensor, streak: torch.Tensor, config: PendulumConfig) -> torch.Tensor:
    """``[N, observation_dim]``: ``[theta, omega]`` (and ``streak / trip_steps`` where the motor can trip)."""
    if not config.trip_steps:
        return torch.stack([theta, omega], -1)
    return torch.stack([theta, omega, streak.to(theta.dtype) / config.trip_steps], -1)


def _advance_streak(streak: torch.Tensor, saturated: torch.Tensor,
                    config: PendulumConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The saturation streak after a step (``+1`` if saturated, else 0) and whether the motor tripped on it."""
    streak = torch.where(saturated, streak + 1, torch.zeros_like(streak))
    tripped = streak >= config.trip_steps if config.trip_steps else torch.zeros_like(saturated)
    return streak, tripped


def _initial_state(num: int, config: PendulumConfig, generator: torch.Generator | None) -> torch.Tensor:
    low, high = config.init_angle
    magnitude = low + (high - low) * torch.rand(num, generator=generator)
    sign = torch.where(torch.rand(num, generator=generator) < 0.5, -1.0, 1.0)
    return torch.stack([sign * magnitude, torch.zeros(num)], -1)  # [theta, omega]


PolicyFn = Callable[[torch.Tensor], torch.Tensor]

#: Episodes per random-number block of :func:`monte_carlo_outcomes`.
_BLOCK = 1024


def monte_carlo_failure_rate(config: PendulumConfig, episodes: int, **kwargs: Any) -> tuple[int, int]:
    """``(failures, episodes)`` of :func:`monte_carlo_outcomes` (same arguments)."""
    failed = monte_carlo_outcomes(config, episodes, **kwargs)
    return int(failed.sum()), int(failed.numel())


@torch.no_grad()
def monte_carlo_outcomes(
    config: PendulumConfig,
    episodes: int,
    *,
    policy: PolicyFn | TensorDictModuleBase | None = None,
    criticality: nn.Module | None = None,
    seed: int = 0,
    batch: int = 1 << 16,
    progress: bool = False,
) -> torch.Tensor:
    """Plain Monte Carlo of the pendulum under ``P``, without the env (the truth of the domain).

    Args:
        config: the domain settings.
        episodes: episodes to run.
        policy: ``observation [N, 2] -> residual action [N]`` (or ``[N, 1]``), or a TorchRL policy
            (a ``TensorDictModuleBase``: it reads ``observation`` / ``time_left`` and writes
            ``action``, deterministically); None: zero residual.
        criticality: a criticality model on ``[theta, omega, time_left, push, weakness]`` whose
            ``max_criticality`` over the candidates the policy reads (a
            :class:`~torchrl_crit.modules.RoutedPolicy`); None: not computed.
        seed: seed of the initial states and perturbations.
        batch: episodes simulated at once (rounded to whole blocks of 1,024; it changes the speed,
            not the episodes).
        progress: show a tqdm bar.

    Returns:
        ``[episodes]`` bool outcomes. Episode ``i``'s initial state and perturbations depend only
        on ``seed`` (one generator per block of 1,024 episodes), not on the policy, the batch or
        ``episodes``: policies run with the same seed are compared on common random numbers
        (paired outcomes; a shorter run is a prefix of a longer one).
    """
    from tqdm.auto import tqdm

    space = pendulum_natural(config)
    cdf = space.natural_probs().cumsum(0)
    act = _policy_function(policy, config, space, criticality)
    blocks_per_batch = max(1, batch // _BLOCK)
    num_blocks = -(-episodes // _BLOCK)
    outcomes = []
    bar = tqdm(total=episodes, desc="pendulum MC", disable=not progress, leave=False)
    for first in range(0, num_blocks, blocks_per_batch):
        # one generator per block of _BLOCK episodes, seeded by (seed, block): episode i is the
        # same whatever the batch, the episode count or the policy (common random numbers)
        generators = [torch.Generator().manual_seed(seed * 1_000_003 + b)
                      for b in range(first, min(first + blocks_per_batch, num_blocks))]
        num = _BLOCK * len(generators)
        state = torch.cat([_initial_state(_BLOCK, config, g) for g in generators])
        theta, omega = state[:, 0], state[:, 1]
        streak = torch.zeros(num, dtype=torch.long)  # consecutive saturated steps (the trip's counter)
        failed = torch.zeros(num, dtype=torch.bool)
        for step in range(config.horizon):
            uniform = torch.cat([torch.rand(_BLOCK, dtype=torch.float64, generator=g) for g in generators])
            index = torch.searchsorted(cdf, uniform, right=True)
            push = space.candidates[index.clamp_max_(space.num_candidates - 1)]
            action = act(_observation(theta, omega, streak, config), step).reshape(num)
            theta, omega, saturated = pendulum_step(theta, omega, action, push, config, return_saturated=True)
            streak, tripped = _advance_streak(streak, saturated, config)
            failed |= (theta.abs() > config.fail_angle) | tripped
            # a failed pendulum is frozen: its episode has ended
            theta = torch.where(failed, torch.zeros_like(theta), theta)
            omega = torch.where(failed, torch.zeros_like(omega), omega)
        outcomes.append(failed)
        bar.update(num)
    bar.close()
    return torch.cat(outcomes)[:episodes] if outcomes else torch.zeros(0, dtype=torch.bool)


def _policy_function(policy: PolicyFn | TensorDictModuleBase | None, config: PendulumConfig,
                     space: PerturbationSpace, criticality: nn.Module | None) -> Callable[[torch.Tensor, int], torch.Tensor]:
    """``(observation [N, observation_dim], step) -> action`` of any accepted ``policy`` argument."""
    if policy is None:
        return lambda observation, step: torch.zeros(observation.shape[0])
    if not isinstance(policy, TensorDictModuleBase):
        return lambda observation, step: policy(observation)
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.core import keys
    from torchrl_crit.core.criticality.scoring import CandidateScorer

    scorer = CandidateScorer(criticality, space.candidates) if criticality is not None else None

    def act(observation: torch.Tensor, step: int) -> torch.Tensor:
        n = observation.shape[0]
        time_left = torch.full((n, 1), (config.horizon - step) / config.horizon)
        td = TensorDict({"observation": observation, TIME_LEFT: time_left}, [n])
        if scorer is not None:  # max_x C(s, x), as CriticalPerturbation writes it
            td[keys.MAX_CRITICALITY] = torch.sigmoid(scorer.logits(torch.cat([observation, time_left], -1))).max(-1).values
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return policy(td)["action"]

    return act


def find_push_scale(
    config: PendulumConfig,
    target_rate: float,
    *,
    policy: PolicyFn | None = None,
    low: float = 1.0,
    high: float = 200.0,
    iterations: int = 14,
    seed: int = 0,
    min_failures: int = 400,
) -> float:
    """The ``push_scale`` whose Monte Carlo failure rate is ``target_rate`` (bisection in log scale).

    Each probe runs ``min_failures / target_rate`` episodes (a ~5% relative error on the rate),
    on common random numbers (the same ``seed``), so the rate is monotone in the scale probe to probe.

    Raises:
        ValueError: if the target is not between the rates at ``low`` and ``high``.
    """
    if not 0.0 < target_rate < 1.0:
        raise ValueError(f"target_rate must lie in (0, 1), got {target_rate}")
    episodes = int(math.ceil(min_failures / target_rate))

    def rate(scale: float) -> float:
        failures, n = monte_carlo_failure_rate(replace(config, push_scale=scale), episodes, policy=policy, seed=seed)
        return failures / n

    if not rate(low) <= target_rate <= rate(high):
        raise ValueError(
            f"target_rate {target_rate} is not reached between push_scale {low} and {high}: widen the range"
        )
    for _ in range(iterations):
        mid = math.sqrt(low * high)
        if rate(mid) < target_rate:
            low = mid
        else:
            high = mid
    return math.sqrt(low * high)


class PendulumPush:
    """Applier of the pendulum: hands the step's ``[push, weakness]`` to :class:`PendulumEnv`."""

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        env.perturbation = perturbation.reshape(*env.batch_size, 2).to(torch.float32)
        return tensordict

    def clear(self, env: Any) -> None:
        env.perturbation = torch.zeros(*env.batch_size, 2)


class PendulumEnv(EnvBase):
    """``num_envs`` pendulums in one TorchRL env (``batch_size [N]``); partial resets by ``"_reset"``.

    Observations: ``"observation"`` ``[N, 2]`` (theta, omega; ``[N, 3]`` with the saturation streak
    ``/ trip_steps`` where the motor can trip) and ``"time_left"`` ``[N, 1]`` (share of the horizon
    left). The action is the residual torque in ``[-1, 1]``. Failure (``|theta| > fail_angle``, or
    ``trip_steps`` saturated steps in a row) terminates; the horizon truncates. Reward:
    ``1 - (theta / fail)^2``.

    Examples:
        >>> env = PendulumEnv(PendulumConfig(), num_envs=4)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([4, 3, 2])
    """

    def __init__(self, config: PendulumConfig | None = None, num_envs: int = 1, *, seed: int = 0) -> None:
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.config = config or PendulumConfig()
        n = num_envs
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, self.config.observation_dim), dtype=torch.float32),
            time_left=Bounded(low=0.0, high=1.0, shape=(n, 1), dtype=torch.float32),
            shape=(n,),
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(n, 1), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {name: Categorical(2, shape=(n, 1), dtype=torch.bool) for name in ("done", "terminated", "truncated")},
            shape=(n,),
        )
        self.state = torch.zeros(n, 2)
        self.steps = torch.zeros(n, dtype=torch.long)
        self.streak = torch.zeros(n, dtype=torch.long)
        self.perturbation = torch.zeros(n, 2)
        self._set_seed(seed)

    def _observe(self) -> dict[str, torch.Tensor]:
        time_left = (self.config.horizon - self.steps).float().div(self.config.horizon).unsqueeze(-1)
        observation = _observation(self.state[:, 0], self.state[:, 1], self.streak, self.config)
        return {"observation": observation, TIME_LEFT: time_left}

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        n = self.batch_size[0]
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(n, dtype=torch.bool) if mask is None else mask.reshape(n)
        fresh = _initial_state(n, self.config, self.generator)
        self.state = torch.where(mask[:, None], fresh, self.state)
        self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        self.streak = torch.where(mask, torch.zeros_like(self.streak), self.streak)
        done = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict({**self._observe(), "done": done, "terminated": done.clone(),
                           "truncated": done.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(-1).clamp(-1.0, 1.0)
        theta, omega, saturated = pendulum_step(self.state[:, 0], self.state[:, 1], action, self.perturbation,
                                                self.config, return_saturated=True)
        self.state = torch.stack([theta, omega], -1)
        self.steps = self.steps + 1
        self.streak, tripped = _advance_streak(self.streak, saturated, self.config)
        terminated = ((theta.abs() > self.config.fail_angle) | tripped).unsqueeze(-1)
        truncated = (self.steps >= self.config.horizon).unsqueeze(-1) & ~terminated
        reward = (1.0 - (theta / self.config.fail_angle) ** 2).unsqueeze(-1)
        return TensorDict({**self._observe(), "reward": reward, "done": terminated | truncated,
                           "terminated": terminated, "truncated": truncated}, batch_size=self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        self.generator = torch.Generator().manual_seed(int(seed or 0))



def linear_residual(observation: torch.Tensor) -> torch.Tensor:
    """The best linear residual of a grid search, ``a = clip(-10 theta - 4 omega, -1, 1)``, on ``[..., 2]`` observations.

    Exact MC at push 18.92 (10^6 episodes, seed 123): 1.59e-4, against 9.63e-4 for the PD controller
    alone; ``env=weak``'s baseline is this residual with a local defect (benchmarks/README.md).
    """
    return (-10.0 * observation[..., 0] - 4.0 * observation[..., 1]).clamp(-1.0, 1.0)


class ResidualPolicyNet(nn.Module):
    """``observation -> tanh(MLP)``: the residual torque in ``[-1, 1]``; zero at initialisation.

    The baseline is the PD controller alone (this net's last layer is zero); finetuning moves it.
    """

    def __init__(self, hidden: tuple[int, ...] = (32, 32), observation_dim: int = 2) -> None:
        super().__init__()
        widths = (observation_dim, *hidden)
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.Linear(a, b), nn.Tanh()]
        last = nn.Linear(widths[-1], 1)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*layers, last)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(observation))


class PendulumDomain(PerturbationDomain):
    """The ground-truth pendulum as a per-step perturbation domain (batched, one TorchRL env).

    Args:
        config: the pendulum settings.
        last_k: positives per failed episode of the finetuning criticality's labels.
        negative_keep: kept share of negative steps in those labels.

    Examples:
        >>> domain = PendulumDomain()
        >>> domain.space.num_candidates, domain.criticality_input_dim
        (121, 5)
    """

    crit_state_keys = ("observation", TIME_LEFT)
    #: the finetuned actor starts at the zero residual: the baseline is the PD controller alone
    actor_init_gain = 0.0

    def __init__(self, config: PendulumConfig | None = None, *, last_k: int = 5, negative_keep: float = 1.0) -> None:
        self.config = config or PendulumConfig()
        self.space = pendulum_natural(self.config)
        self.observation_dim = self.config.observation_dim
        self.action_low = torch.tensor([-1.0])
        self.action_high = torch.tensor([1.0])
        self.labeling = LastKLabeling(last_k=last_k, negative_keep=negative_keep, full_length=None)

    @property
    def criticality_input_dim(self) -> int:
        return self.observation_dim + 1 + self.space.dim

    def make_criticality_model(self, hidden: tuple[int, ...] | None = None) -> nn.Module:
        """The ``pendulum`` preset on ``[observation, time_left, push, weakness]`` (``hidden`` overrides its widths)."""
        from torchrl_crit.core.criticality.presets import make_criticality_model

        overrides: dict[str, Any] = {"hidden": list(hidden)} if hidden else {}
        return make_criticality_model("pendulum", in_features=self.criticality_input_dim, **overrides)

    def make_base_env(self, seed: int = 0, num_envs: int = 1) -> Any:
        """``num_envs`` pendulums in one env, with :class:`ApplyPerturbation` as last transform."""
        from torchrl.envs import TransformedEnv

        from torchrl_crit.envs.transforms import ApplyPerturbation

        return TransformedEnv(PendulumEnv(self.config, num_envs, seed=seed), ApplyPerturbation(PendulumPush(), self.space))

    def make_baseline_policy(self, net: nn.Module | None = None) -> Any:
        """The baseline as a TorchRL policy: the PD controller plus ``net``'s residual (zero by default)."""
        from tensordict.nn import TensorDictModule

        return TensorDictModule(net if net is not None else ResidualPolicyNet(observation_dim=self.observation_dim),
                                in_keys=["observation"],
                                out_keys=["action"])

    def make_batched_env(self, seed: int, num_envs: int) -> Any:
        """The natively batched pendulum (:meth:`make_base_env`): no ``SerialEnv`` around it."""
        return self.make_base_env(seed, num_envs)

    def exact_outcomes(self, policy: Any, episodes: int, *, seed: int, criticality: nn.Module | None = None,
                       progress: bool = False) -> torch.Tensor:
        """Per-episode outcomes of :func:`monte_carlo_outcomes` (seconds for ``10^6`` episodes)."""
        return monte_carlo_outcomes(self.config, episodes, policy=policy, criticality=criticality, seed=seed,
                                    progress=progress)
