"""The Go2 terrain domain: TorchRL env factories, bump space, failure rule and labels.

The simulator is :class:`~torchrl_crit.domains.go2.terrain.Go2TerrainEnv` (Unitree Go2, PD trot
at 200 Hz, height field). The policy observes 48-D and outputs 12-D joint-target corrections in
``[-1, 1]`` (scaled by ``action_scale`` rad); each step a bump from the 4-D grid (10 points per
axis over ``[-1, 1]``: 10,000 candidates) is realised ahead of the robot. The criticality input
is ``[crit_state (36-D robot state + 16-D heightmap), bump (4-D)]`` = 56-D, the ``go2`` preset
(56 -> 256 -> 256 -> 2), labelled by the last-4-steps rule with 1:100 negative downsampling and
early-failure truncation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition
from torchrl_crit.domains.base import PerturbationDomain

__all__ = ["Go2Config", "Go2Domain", "go2_natural"]


def go2_natural(points_per_dim: int = 10, height_tail: float = 0.0,
                height_weights: Sequence[float] | None = None,
                height_levels: int | None = None) -> PerturbationSpace:
    r"""The ``points_per_dim^3 x height_levels`` bumps on ``[-1, 1]^4`` with ``P`` shaped along the height axis.

    .. math:: P(x) \propto \exp(-\lambda |x_{height}|) \quad\text{or}\quad P(x) \propto w_{k(x)}

    uniform over forward, lateral and radius; ``lambda = 0`` without weights is the paper's uniform
    ``P``. ``height_weights`` gives the height marginal directly: one relative weight per height level
    (level ``k`` of ``height_levels``, lowest first), e.g. flat ground with rare tall obstacles. An
    odd ``height_levels`` puts a level at 0 m on a symmetric height range: a flat step (no bump).

    Args:
        points_per_dim: grid points per axis (forward, lateral, radius; and height unless
            ``height_levels`` is given).
        height_tail: ``lambda >= 0``.
        height_weights: ``height_levels`` relative weights ``> 0`` of the height levels (exclusive
            with ``height_tail``).
        height_levels: points on the height axis (None: ``points_per_dim``, the paper's grid).

    Returns:
        The :class:`~torchrl_crit.core.space.PerturbationSpace` (``natural`` is None when uniform).

    Examples:
        >>> space = go2_natural(10, height_tail=4.0)
        >>> height = space.natural_probs().reshape(space.grid_shape).sum((0, 1, 2))  # P's height marginal
        >>> round(float(height[4] / height[0]), 2)  # innermost vs outermost level: e^{4 (1 - 1/9)}
        35.01
        >>> go2_natural(10, height_levels=11).grid_shape  # 11,000 bumps, level 5 of 11 is 0 m
        (10, 10, 10, 11)
    """
    height_levels = points_per_dim if height_levels is None else int(height_levels)
    if height_levels < 2:
        raise ValueError(f"height_levels must be >= 2 (or None: points_per_dim), got {height_levels}")
    space = PerturbationSpace.grid([points_per_dim] * 3 + [height_levels])
    if height_weights is not None:
        weights = _check_height_weights(height_weights, height_levels, height_tail)
        # height is the grid's last (fastest) axis: P(x) = w_k / (sum_j w_j * points^3)
        natural = (weights / weights.sum()).expand(space.grid_shape).reshape(-1) / points_per_dim**3
        return PerturbationSpace(space.candidates, natural=natural, grid_shape=space.grid_shape)
    if height_tail == 0.0:
        return space
    log_natural = -height_tail * space.candidates[:, 3].double().abs()  # P(x) ~ exp(-lambda |x_height|)
    return PerturbationSpace(space.candidates, natural=torch.softmax(log_natural, 0),
                             grid_shape=space.grid_shape)


def _check_height_weights(height_weights: Sequence[float], height_levels: int, height_tail: float) -> torch.Tensor:
    """``height_weights`` as a float64 tensor, or a ValueError saying what is wrong with it."""
    weights = torch.as_tensor([float(w) for w in height_weights], dtype=torch.float64)
    if weights.numel() != height_levels:
        raise ValueError(f"height_weights needs one weight per height level ({height_levels}: height_levels, "
                         f"or points_per_dim when unset), got {weights.numel()}")
    if not bool(torch.isfinite(weights).all() and (weights > 0).all()):
        raise ValueError(f"height_weights must be finite and > 0 (every bump keeps P > 0), got {list(height_weights)}")
    if height_tail != 0.0:
        raise ValueError("give height_weights or height_tail, not both (height_tail shapes the same marginal)")
    return weights


@dataclass
class Go2Config:
    """Settings of the Go2 domain (defaults: the paper's).

    Args:
        env: overrides of :class:`~torchrl_crit.domains.go2.terrain.Go2TerrainConfig` (e.g.
            ``{"height_range": [-0.05, 0.05]}``).
        points_per_dim: grid points per bump dimension (10 -> 10,000 candidates).
        last_k: failed episodes label their last ``k`` steps positive.
        negative_keep: share of negative steps kept (1:100).
        cells_per_dim: two-stage partition of the grid, coarse bins per dimension (one int or 4;
            None: score all candidates each step).
        parallel: run sub-envs in worker processes (``ParallelEnv``) instead of ``SerialEnv``.
        height_tail: tilt of the natural distribution over the bump's height axis,
            ``P(x) ~ exp(-height_tail |x_height|)`` on the grid's ``[-1, 1]`` levels, uniform over the
            other three axes (0: uniform over the 10^4 bumps, the paper's ``P``). A positive tail makes
            large bumps rare, as on naturalistic terrain, so that failures come from rare bumps.
        height_weights: the height marginal of ``P`` as one relative weight per height level (lowest
            first; None: ``height_tail``'s shape), see :func:`go2_natural`.
        height_levels: points on the bump's height axis (None: ``points_per_dim``, the paper's 10^4
            grid). 11 on a symmetric range adds a 0 m level: flat ground as one of ``P``'s bumps.
    """

    env: dict[str, Any] = field(default_factory=dict)
    points_per_dim: int = 10
    last_k: int = 4
    negative_keep: float = 0.01
    cells_per_dim: int | list[int] | None = None
    parallel: bool = False
    height_tail: float = 0.0
    height_weights: list[float] | None = None
    height_levels: int | None = None

    def __post_init__(self) -> None:
        if not self.height_tail >= 0.0:
            raise ValueError(f"height_tail must be >= 0 (0: uniform P), got {self.height_tail}")
        if self.points_per_dim < 2:
            raise ValueError("points_per_dim must be >= 2")
        if self.height_levels is not None and self.height_levels < 2:
            raise ValueError(f"height_levels must be >= 2 (or None: points_per_dim), got {self.height_levels}")
        levels = self.points_per_dim if self.height_levels is None else self.height_levels
        if self.height_weights is not None:
            _check_height_weights(self.height_weights, levels, self.height_tail)
            self.height_weights = [float(w) for w in self.height_weights]
        if self.cells_per_dim is not None:
            cells = [self.cells_per_dim] * 4 if isinstance(self.cells_per_dim, int) else list(self.cells_per_dim)
            points = [self.points_per_dim] * 3 + [levels]
            if len(cells) != 4 or any(p % c for p, c in zip(points, cells, strict=True)):
                raise ValueError(f"cells_per_dim={self.cells_per_dim} must be one int or 4 ints that divide the "
                                 f"grid's points per axis {points} (points_per_dim, and height_levels last)")
            self.cells_per_dim = cells


class Go2Domain(PerturbationDomain):
    """Env factories, failure rule, criticality input and labels of the Go2 terrain domain.

    Args:
        config: the domain settings.

    Examples:
        >>> domain = Go2Domain()
        >>> domain.space.num_candidates, domain.observation_dim, domain.criticality_input_dim
        (10000, 48, 56)
    """

    crit_state_keys = ("crit_state",)
    actor_scale_mapping = "biased_softplus_0.1"  # exploration std 0.1 (0.02 rad) at start
    actor_init_gain = 0.01  # the residual starts at ~0: the baseline begins as the plain PD trot

    def __init__(self, config: Go2Config | None = None) -> None:
        from torchrl_crit.domains.go2.terrain import Go2TerrainConfig

        self.config = config or Go2Config()
        self.env_config = Go2TerrainConfig(**{k: tuple(v) if isinstance(v, list) else v
                                              for k, v in dict(self.config.env).items()})
        self.space = go2_natural(self.config.points_per_dim, self.config.height_tail, self.config.height_weights,
                                 self.config.height_levels)
        self.partition = (
            CellPartition.from_grid(self.space, self.config.cells_per_dim)
            if self.config.cells_per_dim is not None else None
        )
        self.parallel = self.config.parallel
        self.observation_dim = 48
        self.action_low = -torch.ones(12)
        self.action_high = torch.ones(12)
        self.labeling = LastKLabeling(last_k=self.config.last_k, negative_keep=self.config.negative_keep,
                                      full_length=self.env_config.max_steps)

    @property
    def criticality_input_dim(self) -> int:
        return 52 + self.space.dim

    def make_criticality_model(self, hidden: tuple[int, ...] | None = None) -> nn.Module:
        """The ``go2`` preset (56 -> 256 -> 256 -> 2), or an MLP with other ``hidden`` widths."""
        from torchrl_crit.core.criticality.presets import make_criticality_model

        return make_criticality_model("go2", **({"hidden": list(hidden)} if hidden else {}))

    def make_gym_env(self) -> Any:
        """The plain gymnasium env (no perturbation transform)."""
        from torchrl_crit.domains.go2.terrain import Go2TerrainEnv

        return Go2TerrainEnv(self.env_config)

    def make_base_env(self, seed: int = 0) -> Any:
        """One env: ``GymWrapper`` over :class:`Go2TerrainEnv` plus the bump applier."""
        from torchrl.envs import GymWrapper, TransformedEnv

        from torchrl_crit.envs.appliers import TerrainBump
        from torchrl_crit.envs.transforms import ApplyPerturbation

        env = TransformedEnv(GymWrapper(self.make_gym_env()), ApplyPerturbation(TerrainBump(), self.space))
        env.set_seed(seed)
        return env
