"""The criticality model as a TensorDictModule with declared keys."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_crit.core import keys
from torchrl_crit.core.criticality.presets import make_criticality_model
from torchrl_crit.core.criticality.scoring import CandidateScorer

__all__ = ["CriticalityModule"]


class CriticalityModule(TensorDictModuleBase):
    """Reads a criticality input and writes the failure logit and ``C = sigmoid(logit)``.

    Args:
        model: a criticality network (see :func:`make_criticality_model`).
        in_keys: ``[input_key]``; default ``["criticality_input"]``.
        out_keys: ``[logit_key, probability_key]``; default
            ``["criticality_logit", "criticality"]``.

    Examples:
        >>> from tensordict import TensorDict
        >>> module = CriticalityModule.from_preset("libero")
        >>> td = module(TensorDict({"criticality_input": torch.zeros(4, 92)}, batch_size=[4]))
        >>> td["criticality"].shape
        torch.Size([4])
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        in_keys: Sequence[str] | None = None,
        out_keys: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        self.in_keys = list(in_keys) if in_keys is not None else [keys.CRITICALITY_INPUT]
        self.out_keys = (
            list(out_keys) if out_keys is not None else [keys.CRITICALITY_LOGIT, keys.CRITICALITY]
        )
        if len(self.in_keys) != 1 or len(self.out_keys) != 2:
            raise ValueError("CriticalityModule takes one in_key and two out_keys (logit, probability)")
        self.model = model

    @classmethod
    def from_preset(cls, name: str, **kwargs) -> CriticalityModule:
        """A module around a freshly initialised preset network (see :data:`PRESETS`)."""
        return cls(make_criticality_model(name), **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the logit and probability entries into ``tensordict``."""
        logit = self.model(tensordict.get(self.in_keys[0]))
        tensordict.set(self.out_keys[0], logit)
        tensordict.set(self.out_keys[1], torch.sigmoid(logit))
        return tensordict

    def scorer(self, candidates: torch.Tensor, *, factored: bool = True) -> CandidateScorer:
        """A :class:`CandidateScorer` sharing this module's network."""
        return CandidateScorer(self.model, candidates, factored=factored)
