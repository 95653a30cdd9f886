"""The finetuning objectives, one per module as in TorchRL's ``torchrl.objectives``.

- :mod:`~torchrl_crit.objectives.awr_bc`: :class:`AWRBCLoss`, advantage-weighted BC + value (Go2);
- :mod:`~torchrl_crit.objectives.offline_ppo`: :class:`OfflinePPOLoss` and its per-task weights (ManiSkill);
- :mod:`~torchrl_crit.objectives.failure_critic`: :class:`FailureCriticBCLoss`, a failure critic with a BC anchor;
- :mod:`~torchrl_crit.objectives.crash_hinge`: :class:`CrashHingeRepulsion`, the auxiliary crash term;
- :mod:`~torchrl_crit.objectives.returns`: Monte-Carlo returns and crash flags the objectives read.
"""

from torchrl_crit.objectives.awr_bc import AWRBCLoss
from torchrl_crit.objectives.crash_hinge import CrashHingeRepulsion
from torchrl_crit.objectives.failure_critic import FailureCriticBCLoss
from torchrl_crit.objectives.offline_ppo import OfflinePPOLoss, task_weights_from_failures
from torchrl_crit.objectives.returns import crash_steps, episode_returns, monte_carlo_return

__all__ = [
    "AWRBCLoss",
    "CrashHingeRepulsion",
    "FailureCriticBCLoss",
    "OfflinePPOLoss",
    "crash_steps",
    "episode_returns",
    "monte_carlo_return",
    "task_weights_from_failures",
]
