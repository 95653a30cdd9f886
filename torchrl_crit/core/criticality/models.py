"""Criticality networks ``C_phi(s) = P(failure | s)``: an MLP and a Pre-LN residual MLP.

Both return the *failure logit* ``l`` with ``C = sigmoid(l)``. A ``"two_class"`` head has two
outputs ``(l_0, l_1)`` as in the paper and returns ``l = l_1 - l_0``; since
``softmax(l_0, l_1)_1 = sigmoid(l_1 - l_0)``, two-class cross-entropy on ``(l_0, l_1)`` equals
binary cross-entropy on ``l``, so one loss trains both heads.

Every network is ``trunk(first_linear(x))``: the split lets
:class:`~torchrl_crit.CandidateScorer` factor the first layer over ``[state, perturbation]``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import nn

__all__ = ["ACTIVATIONS", "CriticalityMLP", "ResidualCriticalityMLP", "build_criticality_model"]

#: Activation names accepted by the networks.
ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU}
HEADS = ("two_class", "logit")

#: In-place versions of the activations, for :meth:`buffered_trunk`.
_INPLACE_ACTIVATIONS: dict[type, Callable[[torch.Tensor], torch.Tensor]] = {
    nn.ReLU: torch.relu_,
    nn.Tanh: torch.tanh_,
    nn.GELU: torch.ops.aten.gelu_,
    nn.SiLU: lambda x: nn.functional.silu(x, inplace=True),
}

#: ``buffer(rows, width, slot) -> Tensor``: a workspace reused across calls.
BufferFn = Callable[[int, int, int], torch.Tensor]


def _inplace(activation: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    return _INPLACE_ACTIVATIONS[type(activation)]


def _linear_into(linear: nn.Linear, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.addmm(linear.bias, x, linear.weight.T, out=out)


def _head_into_logit(head: nn.Linear, x: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "two_class":  # l1 - l0 = x (w1 - w0) + (b1 - b0)
        return torch.addmv(head.bias[1] - head.bias[0], x, head.weight[1] - head.weight[0])
    return torch.addmv(head.bias[0], x, head.weight[0])


def _activation(name: str) -> nn.Module:
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {name!r}")
    return ACTIVATIONS[name]()


def _head(width: int, head: str) -> nn.Linear:
    if head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}")
    return nn.Linear(width, 2 if head == "two_class" else 1)


def _head_logit(out: torch.Tensor, head: str) -> torch.Tensor:
    if head == "two_class":
        return out[..., 1] - out[..., 0]  # softmax(l0, l1)[1] = sigmoid(l1 - l0)
    return out.squeeze(-1)


class _CriticalityNet(nn.Module, abc.ABC):
    """Shared parts: ``config`` for rebuilding, ``forward = trunk(first_linear(x))``."""

    config: dict[str, Any]
    first_linear: nn.Linear | None

    @property
    def in_features(self) -> int:
        return int(self.config["in_features"])

    #: Whether :meth:`buffered_trunk` is available (eval-mode inference in reused buffers).
    supports_buffered_inference: bool = False

    @abc.abstractmethod
    def trunk(self, pre_activation: torch.Tensor) -> torch.Tensor:
        """Everything after the first linear layer; returns the failure logit."""

    def buffered_trunk(self, x: torch.Tensor, buffer: BufferFn) -> torch.Tensor:
        """:meth:`trunk` in eval mode without autograd, writing into reused buffers.

        Args:
            x: first-layer output ``[rows, width]``, owned by the caller's slot 0 (overwritten).
            buffer: ``buffer(rows, width, slot)`` returning a workspace tensor.

        Returns:
            Failure logits ``[rows]`` (a fresh tensor).
        """
        return self.trunk(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Failure logit ``l`` of inputs ``x`` (shape ``[..., in_features]`` -> ``[...]``)."""
        if x.shape[-1] != self.in_features:
            raise ValueError(
                f"criticality input has {x.shape[-1]} features, the model expects "
                f"{self.in_features}: pad or slice the input to match"
            )
        if self.first_linear is None:
            return self.trunk(x)
        return self.trunk(self.first_linear(x))


class CriticalityMLP(_CriticalityNet):
    """Plain MLP ``in -> hidden... -> head`` with optional input LayerNorm and dropout.

    Args:
        in_features: input size.
        hidden: hidden layer widths, e.g. ``(256, 256)`` (Go2).
        head: ``"two_class"`` (2 outputs, Go2/ManiSkill) or ``"logit"`` (1 output).
        activation: ``"relu"``, ``"gelu"``, ``"tanh"`` or ``"silu"``.
        dropout: dropout after every hidden activation.
        input_layernorm: a LayerNorm on the input (RoboTwin); the first layer then cannot
            be factored and candidate scoring falls back to concatenation.

    Examples:
        >>> net = CriticalityMLP(56, (256, 256))
        >>> net(torch.zeros(3, 56)).shape
        torch.Size([3])
    """

    def __init__(
        self,
        in_features: int,
        hidden: tuple[int, ...] | list[int] = (256, 256),
        *,
        head: Literal["two_class", "logit"] = "two_class",
        activation: str = "relu",
        dropout: float = 0.0,
        input_layernorm: bool = False,
    ) -> None:
        super().__init__()
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must list at least one layer width, each >= 1, got {list(hidden)}")
        self.config = dict(
            architecture="mlp", in_features=int(in_features), hidden=list(hidden), head=head,
            activation=activation, dropout=float(dropout), input_layernorm=bool(input_layernorm),
        )
        self.head_kind = head
        self.input_norm = nn.LayerNorm(in_features) if input_layernorm else None
        widths = (in_features, *hidden)
        linears = [nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)]
        self.input_linear = linears[0]
        layers: list[nn.Module] = []
        for i, linear in enumerate(linears):
            if i > 0:
                layers.append(linear)
            layers.append(_activation(activation))
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
        self.hidden_layers = nn.Sequential(*layers)
        self.head = _head(hidden[-1], head)
        self.first_linear = None if input_layernorm else self.input_linear
        self.supports_buffered_inference = not input_layernorm and activation in ACTIVATIONS

    def buffered_trunk(self, x: torch.Tensor, buffer: BufferFn) -> torch.Tensor:
        """:meth:`trunk` in reused buffers: ``addmm(out=...)`` and in-place activations."""
        slot = 0
        for layer in self.hidden_layers:
            if isinstance(layer, nn.Linear):
                slot = 1 - slot
                x = _linear_into(layer, x, buffer(x.shape[0], layer.out_features, slot))
            elif not isinstance(layer, nn.Dropout):  # dropout is the identity in eval mode
                _inplace(layer)(x)
        return _head_into_logit(self.head, x, self.head_kind)

    def trunk(self, pre_activation: torch.Tensor) -> torch.Tensor:
        """Failure logit from the first layer's output (or from raw input with LayerNorm)."""
        if self.input_norm is not None:
            pre_activation = self.input_linear(self.input_norm(pre_activation))
        return _head_logit(self.head(self.hidden_layers(pre_activation)), self.head_kind)


class _PreLNBlock(nn.Module):
    """``x + Dropout(f(LN(x)))`` with ``f`` = ``depth`` linear layers and activations."""

    def __init__(self, width: int, depth: int, activation: str, dropout: float) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.LayerNorm(width)]
        for i in range(depth):
            layers += [nn.Linear(width, width)]
            if i < depth - 1:
                layers += [_activation(activation)]
        layers += [nn.Dropout(dropout)] if dropout > 0 else []
        self.body = nn.Sequential(*layers)
        self.act = _activation(activation) if depth == 1 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.body(x)
        return x + (self.act(out) if self.act is not None else out)


class ResidualCriticalityMLP(_CriticalityNet):
    """Pre-LN residual MLP: ``Linear(in, width) -> blocks -> LN -> head``.

    A block is ``x + Dropout(f(LN(x)))`` where ``f`` holds ``block_depth`` linear layers
    (``Linear -> act -> Linear`` for depth 2; ``act(Linear)`` for depth 1).

    Args:
        in_features: input size.
        width: residual stream width (LIBERO 128, ManiSkill 512).
        num_blocks: number of residual blocks.
        block_depth: linear layers per block (1 or 2).
        head: ``"two_class"`` or ``"logit"``.
        activation: activation name.
        dropout: dropout at the end of each block's branch.

    Examples:
        >>> net = ResidualCriticalityMLP(92, width=128, num_blocks=4, dropout=0.1)
        >>> net(torch.zeros(2, 92)).shape
        torch.Size([2])
    """

    def __init__(
        self,
        in_features: int,
        *,
        width: int = 128,
        num_blocks: int = 4,
        block_depth: int = 2,
        head: Literal["two_class", "logit"] = "logit",
        activation: str = "gelu",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if width < 1 or num_blocks < 1 or block_depth not in (1, 2):
            raise ValueError(f"width and num_blocks must be >= 1 and block_depth 1 or 2, got {width}, {num_blocks} "
                             f"and {block_depth}")
        self.config = dict(
            architecture="residual_mlp", in_features=int(in_features), width=int(width),
            num_blocks=int(num_blocks), block_depth=int(block_depth), head=head,
            activation=activation, dropout=float(dropout),
        )
        self.head_kind = head
        self.first_linear = nn.Linear(in_features, width)
        self.blocks = nn.Sequential(
            *[_PreLNBlock(width, block_depth, activation, dropout) for _ in range(num_blocks)]
        )
        self.final_norm = nn.LayerNorm(width)
        self.head = _head(width, head)
        self.supports_buffered_inference = True

    def buffered_trunk(self, x: torch.Tensor, buffer: BufferFn) -> torch.Tensor:
        """:meth:`trunk` in reused buffers; the residual stream ``x`` is updated in place."""
        rows, width = x.shape
        normed, branch, inner = buffer(rows, width, 1), buffer(rows, width, 2), buffer(rows, width, 3)
        mean, rstd = buffer(rows, 1, 4), buffer(rows, 1, 5)

        def layer_norm(norm: nn.LayerNorm, source: torch.Tensor) -> torch.Tensor:
            torch.ops.aten.native_layer_norm.out(
                source, norm.normalized_shape, norm.weight, norm.bias, norm.eps,
                out0=normed, out1=mean, out2=rstd,
            )
            return normed

        for block in self.blocks:
            layers = [m for m in block.body if not isinstance(m, nn.Dropout)]
            h = layer_norm(layers[0], x)
            linears = [m for m in layers[1:] if isinstance(m, nn.Linear)]
            h = _linear_into(linears[0], h, branch)
            if len(linears) == 2:
                _inplace(layers[2])(h)
                h = _linear_into(linears[1], h, inner)
            else:
                _inplace(block.act)(h)
            x.add_(h)  # x + f(LN(x))
        return _head_into_logit(self.head, layer_norm(self.final_norm, x), self.head_kind)

    def trunk(self, pre_activation: torch.Tensor) -> torch.Tensor:
        """Failure logit from the input projection's output."""
        return _head_logit(self.head(self.final_norm(self.blocks(pre_activation))), self.head_kind)


def build_criticality_model(config: dict[str, Any]) -> _CriticalityNet:
    """Rebuild a network from its ``config`` dict (as stored in a checkpoint).

    Args:
        config: ``model.config`` of a :class:`CriticalityMLP` or :class:`ResidualCriticalityMLP`.

    Returns:
        A freshly initialised network of that architecture.
    """
    config = dict(config)
    architecture = config.pop("architecture", None)
    if architecture == "mlp":
        return CriticalityMLP(**config)
    if architecture == "residual_mlp":
        return ResidualCriticalityMLP(**config)
    raise ValueError(f"unknown criticality architecture {architecture!r} (use 'mlp' or 'residual_mlp')")
