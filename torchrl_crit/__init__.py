"""torchrl-crit: criticality-guided importance sampling for finetuning robot policies.

The public API is re-exported here; ``torchrl_crit.core`` needs only torch and tensordict.
"""

from torchrl_crit.core import *  # noqa: F403
from torchrl_crit.core import __all__ as _core_all

__version__ = "0.1.0"

__all__ = [*_core_all, "__version__"]
