r"""The pendulum's residual policies: the best linear residual of a grid search, and the actor's network."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["linear_residual", "ResidualPolicyNet"]

def linear_residual(observation: torch.Tensor) -> torch.Tensor:
    """The best linear residual of a grid search, ``a = clip(-10 theta - 4 omega, -1, 1)``, on ``[..., 2]`` observations.

    Exact MC at push 18.92 (10^6 episodes, seed 123): 1.59e-4, against 9.63e-4 for the PD controller
    alone; ``env=weak``'s baseline is this residual with a local defect (studies/evolve_effect/README.md).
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
