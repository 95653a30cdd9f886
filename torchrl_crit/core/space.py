r"""Finite perturbation spaces: a candidate set with its natural distribution ``P``.

A Cartesian grid such as 11 points per axis over ``[-1, 1]^3`` (1,331 force directions) or 10
per axis over ``[-1, 1]^4`` (10,000 terrain bumps) is the usual case; any ``[K, D]`` candidate
table works. ``P`` is uniform unless given (NADE-style naturalistic distributions are
supported).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torchrl_crit.core.proposal import validate_natural

__all__ = ["PerturbationSpace", "cartesian_grid"]


def cartesian_grid(points_per_dim: Sequence[int], low: Sequence[float], high: Sequence[float]) -> torch.Tensor:
    """All points of a regular grid, last dimension fastest.

    Args:
        points_per_dim: grid points along each dimension, e.g. ``[11, 11, 11]``.
        low: lower end of each dimension.
        high: upper end of each dimension.

    Returns:
        ``[prod(points_per_dim), D]`` float32 candidates.

    Examples:
        >>> cartesian_grid([3, 2], [-1, 0], [1, 1]).tolist()
        [[-1.0, 0.0], [-1.0, 1.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]]
    """
    if not len(points_per_dim) == len(low) == len(high) or not points_per_dim:
        raise ValueError("points_per_dim, low and high must have one entry per dimension (>= 1)")
    if any(n < 1 for n in points_per_dim):
        raise ValueError(f"points_per_dim must be >= 1, got {list(points_per_dim)}")
    axes = [
        torch.linspace(lo, hi, n) if n > 1 else torch.tensor([(lo + hi) / 2.0])
        for n, lo, hi in zip(points_per_dim, low, high, strict=True)
    ]
    return torch.cartesian_prod(*axes).reshape(-1, len(axes)).float()


@dataclass
class PerturbationSpace:
    """A finite set of candidate perturbations and the natural distribution over them.

    Args:
        candidates: ``[K, D]`` candidate perturbations (in the model's coordinates, e.g.
            ``[-1, 1]^D``; appliers scale them to physical units).
        natural: ``[K]`` probabilities ``P`` (default uniform).
        grid_shape: points per dimension when the candidates form a Cartesian grid.

    Examples:
        >>> space = PerturbationSpace.grid(11, dims=3)
        >>> space.num_candidates, space.dim
        (1331, 3)
    """

    candidates: torch.Tensor
    natural: torch.Tensor | None = None
    grid_shape: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        self.candidates = torch.as_tensor(self.candidates, dtype=torch.float32)
        if self.candidates.ndim != 2 or self.candidates.shape[0] == 0:
            raise ValueError(
                f"candidates must be [K, D] with K > 0, got shape {tuple(self.candidates.shape)}"
            )
        self.natural = validate_natural(self.natural, self.num_candidates)
        if self.natural is not None and self.natural.ndim != 1:
            raise ValueError("natural must be a single [K] probability vector")
        if self.grid_shape is not None:
            self.grid_shape = tuple(int(n) for n in self.grid_shape)
            if torch.Size(self.grid_shape).numel() != self.num_candidates:
                raise ValueError(f"grid_shape {self.grid_shape} does not hold {self.num_candidates} candidates")

    @classmethod
    def grid(
        cls,
        points_per_dim: int | Sequence[int],
        *,
        dims: int | None = None,
        low: float | Sequence[float] = -1.0,
        high: float | Sequence[float] = 1.0,
        natural: torch.Tensor | None = None,
    ) -> PerturbationSpace:
        """A Cartesian grid space, e.g. ``grid(11, dims=3)`` (ManiSkill) or ``grid(10, dims=4)`` (Go2).

        Args:
            points_per_dim: points per dimension (an int repeats over ``dims``).
            dims: number of dimensions when ``points_per_dim`` is an int.
            low: lower bound(s).
            high: upper bound(s).
            natural: optional ``[K]`` natural distribution.

        Returns:
            The space.
        """
        if isinstance(points_per_dim, int) and not isinstance(points_per_dim, bool):
            if dims is None:
                raise ValueError("give dims when points_per_dim is a single int")
            points_per_dim = [points_per_dim] * dims
        if not isinstance(points_per_dim, Sequence) or not all(
                isinstance(p, int) and not isinstance(p, bool) for p in points_per_dim):
            raise TypeError(f"points_per_dim must be a whole number of points (or one per dimension), got "
                            f"{points_per_dim!r}: e.g. grid(11, dims=3) or grid([10, 10, 10, 11])")
        dims = len(points_per_dim)
        low = [float(low)] * dims if isinstance(low, (int, float)) else list(low)
        high = [float(high)] * dims if isinstance(high, (int, float)) else list(high)
        return cls(cartesian_grid(points_per_dim, low, high), natural=natural, grid_shape=tuple(points_per_dim))

    @property
    def num_candidates(self) -> int:
        return int(self.candidates.shape[0])

    @property
    def dim(self) -> int:
        return int(self.candidates.shape[1])

    @property
    def low(self) -> torch.Tensor:
        """Per-dimension minimum over the candidates."""
        return self.candidates.min(0).values

    @property
    def high(self) -> torch.Tensor:
        """Per-dimension maximum over the candidates."""
        return self.candidates.max(0).values

    def natural_probs(self) -> torch.Tensor:
        """``P`` as a float64 ``[K]`` vector (uniform when not given)."""
        if self.natural is None:
            return torch.full((self.num_candidates,), 1.0 / self.num_candidates, dtype=torch.float64)
        return self.natural
