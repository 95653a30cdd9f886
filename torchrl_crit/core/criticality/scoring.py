"""Scoring every candidate perturbation for a batch of states, with a factored first layer.

For an input ``x = [s, p]`` the first layer splits as ``W x + b = (W_s s + b) + W_p p``. The
state part is computed once per state (``[B, H]``) and the candidate part once per candidate
set (``[K, H]``, cached); their broadcast sum ``[B, K, H]`` feeds the rest of the network as one
``[B*K, H]`` matrix. This saves the ``B*K*(D_s + D_p)*H`` multiply-adds of the naive
concatenation and the ``[B, K, D_s + D_p]`` input copy, and gives the same logits.

In eval mode without autograd the factored path also runs the rest of the network in reused
workspace buffers (``addmm(out=...)`` and in-place activations): a fresh ``[B*K, H]`` tensor per
layer costs page faults on first touch that are comparable to the GEMM itself on a CPU.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["CandidateScorer", "score_candidates_naive"]


def score_candidates_naive(
    model: nn.Module, states: torch.Tensor, candidates: torch.Tensor
) -> torch.Tensor:
    """Failure logits of every ``[state, candidate]`` pair by explicit concatenation.

    Args:
        model: a criticality network on ``[state, perturbation]`` inputs.
        states: ``[B, D_s]``.
        candidates: ``[K, D_p]``.

    Returns:
        Logits ``[B, K]``.
    """
    batch, num_candidates = states.shape[0], candidates.shape[0]
    pairs = torch.cat(
        [
            states.unsqueeze(1).expand(batch, num_candidates, states.shape[-1]),
            candidates.unsqueeze(0).expand(batch, num_candidates, candidates.shape[-1]),
        ],
        dim=-1,
    )
    return model(pairs.reshape(batch * num_candidates, -1)).reshape(batch, num_candidates)


class CandidateScorer(nn.Module):
    r"""Criticality of every candidate perturbation for each state in a batch.

    .. math::

        C(s, p_k) = \sigma\big(g(W_s s + b + W_p p_k)\big), \quad k = 1..K

    Args:
        model: a torchrl_crit criticality network whose input is ``[state, perturbation]``.
        candidates: the candidate set ``[K, D_p]`` (e.g. an 11^3 force grid).
        factored: use the factored first layer (default); ``False`` concatenates.
        max_rows: largest ``B*K`` evaluated in one call (bounds memory; larger batches are
            scored in chunks of states).

    Examples:
        >>> from torchrl_crit import make_criticality_model
        >>> scorer = CandidateScorer(make_criticality_model("go2"), torch.rand(10_000, 4))
        >>> scorer(torch.zeros(2, 52)).shape
        torch.Size([2, 10000])
    """

    def __init__(
        self,
        model: nn.Module,
        candidates: torch.Tensor,
        *,
        factored: bool = True,
        max_rows: int = 1 << 17,
    ) -> None:
        super().__init__()
        candidates = torch.as_tensor(candidates, dtype=torch.float32)
        if candidates.ndim != 2 or candidates.shape[0] == 0:
            raise ValueError(f"candidates must be [K, D_p] with K > 0, got {tuple(candidates.shape)}")
        in_features = getattr(model, "in_features", None)
        if in_features is not None and candidates.shape[1] >= in_features:
            raise ValueError(
                f"candidates have {candidates.shape[1]} features but the model takes "
                f"{in_features} in total: the input must be [state, perturbation]"
            )
        self.model = model
        self.register_buffer("candidates", candidates)
        self.factored = bool(factored) and getattr(model, "first_linear", None) is not None
        self.max_rows = int(max_rows)
        self._cache_key: tuple | None = None
        self._candidate_projection: torch.Tensor | None = None
        self._buffered = self.factored and getattr(model, "supports_buffered_inference", False)
        self._workspace: dict[tuple[int, int, int], torch.Tensor] = {}

    @property
    def num_candidates(self) -> int:
        return int(self.candidates.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.model.in_features - self.candidates.shape[1])

    def _projection(self) -> torch.Tensor:
        weight = self.model.first_linear.weight
        key = (weight.data_ptr(), weight._version, self.candidates.data_ptr())
        if self._cache_key != key or self._candidate_projection is None:
            w_p = weight[:, self.state_dim :]
            self._candidate_projection = (self.candidates @ w_p.T).detach()
            self._cache_key = key
        return self._candidate_projection

    def logits(self, states: torch.Tensor) -> torch.Tensor:
        """Failure logits ``[B, K]`` for states ``[B, D_s]`` (or ``[D_s]`` -> ``[K]``)."""
        squeeze = states.ndim == 1
        states = states.reshape(-1, states.shape[-1]) if not squeeze else states.unsqueeze(0)
        if states.shape[-1] != self.state_dim:
            raise ValueError(
                f"states have {states.shape[-1]} features, expected state_dim = {self.state_dim}"
            )
        states = states.to(self.candidates.dtype)
        rows_per_chunk = max(1, self.max_rows // self.num_candidates)
        if states.shape[0] <= rows_per_chunk:
            logits = self._logits(states)
        else:
            logits = torch.cat([self._logits(chunk) for chunk in states.split(rows_per_chunk)])
        return logits.squeeze(0) if squeeze else logits

    def _logits(self, states: torch.Tensor) -> torch.Tensor:
        if not self.factored:
            return score_candidates_naive(self.model, states, self.candidates)
        first = self.model.first_linear
        state_part = self._state_part(states)
        batch, num_candidates, hidden = states.shape[0], self.num_candidates, first.out_features
        if self._buffered and not torch.is_grad_enabled() and not self.model.training:
            x = self._buffer(batch * num_candidates, hidden, 0)
            torch.add(state_part.unsqueeze(1), self._projection().unsqueeze(0),
                      out=x.view(batch, num_candidates, hidden))  # (W_s s + b) + W_p p
            return self.model.buffered_trunk(x, self._buffer).reshape(batch, num_candidates)
        pre = state_part.unsqueeze(1) + self._projection().unsqueeze(0)  # [B, K, H] = (W_s s + b) + W_p p
        return self.model.trunk(pre.reshape(batch * num_candidates, hidden)).reshape(batch, num_candidates)

    def _state_part(self, states: torch.Tensor) -> torch.Tensor:
        """The state half of the first layer, ``W_s s + b`` (``[B, H]``)."""
        first = self.model.first_linear
        return torch.addmm(first.bias, states, first.weight[:, : self.state_dim].T)

    def _buffer(self, rows: int, width: int, slot: int) -> torch.Tensor:
        """A workspace tensor ``[rows, width]`` kept across calls (``slot`` tells users apart)."""
        key = (rows, width, slot)
        if key not in self._workspace:
            self._workspace[key] = torch.empty(rows, width, dtype=self.candidates.dtype,
                                               device=self.candidates.device)
        return self._workspace[key]

    def subset_logits(self, states: torch.Tensor, candidate_index: torch.Tensor) -> torch.Tensor:
        """Failure logits of a different subset of candidates per state.

        Args:
            states: ``[B, D_s]``.
            candidate_index: ``[B, S]`` indices into :attr:`candidates` (e.g. one cell each).

        Returns:
            Logits ``[B, S]``.
        """
        if states.ndim != 2 or candidate_index.shape[0] != states.shape[0]:
            raise ValueError("states must be [B, D_s] and candidate_index [B, S] with the same B")
        states = states.to(self.candidates.dtype)
        batch, size = candidate_index.shape
        if not self.factored:
            pairs = torch.cat([states.unsqueeze(1).expand(batch, size, states.shape[-1]),
                               self.candidates[candidate_index]], -1)
            return self.model(pairs.reshape(batch * size, -1)).reshape(batch, size)
        state_part = self._state_part(states)
        pre = state_part.unsqueeze(1) + self._projection()[candidate_index]  # + W_p p for the subset
        pre = pre.reshape(batch * size, -1)
        if self._buffered and not torch.is_grad_enabled() and not self.model.training:
            return self.model.buffered_trunk(pre, self._buffer).reshape(batch, size)
        return self.model.trunk(pre).reshape(batch, size)

    def subset(self, states: torch.Tensor, candidate_index: torch.Tensor) -> torch.Tensor:
        """Failure probabilities of a per-state subset of candidates, ``[B, S]``."""
        with torch.no_grad():
            return torch.sigmoid(self.subset_logits(states, candidate_index))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """Failure probabilities ``C(s, p_k)``, shape ``[B, K]``."""
        with torch.no_grad():
            return torch.sigmoid(self.logits(states))
