r"""The pendulum's dynamics as plain torch: settings, the natural distribution ``P``, one step, the motor trip."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchrl_crit.core.space import PerturbationSpace

__all__ = ["TIME_LEFT", "PendulumConfig", "pendulum_natural", "pendulum_step"]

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
