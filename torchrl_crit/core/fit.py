r"""Training a criticality model: BCE, AdamW/Adam, stratified split, best validation AP.

.. math::

    \mathcal{L}(\phi) = -\tfrac{1}{N} \sum_i \big[\rho\, y_i \log \sigma(l_i)
        + (1 - y_i) \log(1 - \sigma(l_i))\big],
    \qquad \rho = N_- / N_+ \text{ if class-balanced else } 1

The checkpoint kept is the epoch with the best validation average precision (PR-AUC), as the
paper prescribes; metrics come from scikit-learn.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn import metrics as skm
from sklearn.model_selection import train_test_split
from torch import nn
from tqdm.auto import tqdm

from torchrl_crit.core.criticality.models import build_criticality_model
from torchrl_crit.core.io import atomic_torch_save

__all__ = [
    "FitConfig",
    "FitResult",
    "criticality_from_checkpoint",
    "criticality_metrics",
    "expected_calibration_error",
    "fit_criticality",
    "load_criticality",
    "predict_proba",
    "save_criticality",
]


@dataclass
class FitConfig:
    """Training settings of a criticality model; defaults are the Go2 setting.

    Args:
        epochs: passes over the training split (Go2: 100).
        batch_size: minibatch size (Go2: 512).
        lr: learning rate (Go2: 1e-3).
        weight_decay: decoupled weight decay (AdamW) or L2 (Adam).
        optimizer: ``"adam"`` (Go2) or ``"adamw"`` (RoboTwin, real robot).
        class_balanced: BCE ``pos_weight = N_neg / N_pos`` (RoboTwin).
        val_fraction: share of samples held out, stratified, for model selection.
        patience: stop after this many epochs without a better validation score (None: never).
        seed: seed of the split, the initialisation order and the shuffling.
        progress: show a tqdm bar over epochs.
        select_by: the validation score that picks the epoch kept: ``"average_precision"``
            (the paper's rule, for ranking) or ``"log_loss"`` (weighted BCE, for calibrated
            failure values used in absolute terms by importance sampling).
    """

    epochs: int = 100
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 0.0
    optimizer: str = "adam"  # "adam" | "adamw" (str, not Literal: OmegaConf types the recipe's criticality.fit by it)
    class_balanced: bool = False
    val_fraction: float = 0.15
    patience: int | None = None
    seed: int = 0
    progress: bool = True
    select_by: str = "average_precision"  # "average_precision" | "log_loss"

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs} and {self.batch_size}")
        if not self.lr > 0.0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not self.weight_decay >= 0.0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if self.select_by not in ("average_precision", "log_loss"):
            raise ValueError(f"select_by must be 'average_precision' or 'log_loss', got {self.select_by!r}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.optimizer not in ("adam", "adamw"):
            raise ValueError(f"optimizer must be 'adam' or 'adamw', got {self.optimizer!r}")
        if self.patience is not None and self.patience < 1:
            raise ValueError("patience must be >= 1 or None")


@dataclass
class FitResult:
    """Outcome of :func:`fit_criticality`: the best model and what led to it."""

    model: nn.Module
    best_epoch: int
    val_metrics: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    val_labels: np.ndarray | None = None  # held-out labels, for PR curves and reliability plots
    val_probs: np.ndarray | None = None  # the best model's probabilities on them


def expected_calibration_error(labels: np.ndarray, probs: np.ndarray, *, n_bins: int = 10) -> float:
    r"""Expected calibration error over equal-width probability bins.

    .. math::

        \mathrm{ECE} = \sum_b \tfrac{n_b}{N} \,|\bar y_b - \bar p_b|

    Args:
        labels: binary labels, shape ``[N]``.
        probs: predicted failure probabilities, shape ``[N]``.
        n_bins: number of equal-width bins on ``[0, 1]``.

    Returns:
        ECE in ``[0, 1]``.
    """
    labels = np.asarray(labels, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    bins = np.clip((probs * n_bins).astype(int), 0, n_bins - 1)
    label_sums = np.bincount(bins, weights=labels, minlength=n_bins)
    prob_sums = np.bincount(bins, weights=probs, minlength=n_bins)
    return float(np.abs(label_sums - prob_sums).sum() / max(len(labels), 1))  # sum_b n_b/N |y_b - p_b|


def criticality_metrics(labels: Any, probs: Any) -> dict[str, float]:
    """Average precision, ROC AUC, accuracy at 0.5, Brier score and ECE (scikit-learn).

    Args:
        labels: binary labels (array-like, ``[N]``); both classes must be present.
        probs: predicted failure probabilities (array-like, ``[N]``).

    Returns:
        ``{"average_precision", "roc_auc", "accuracy", "brier", "ece", "positive_rate", "n"}``.

    Raises:
        ValueError: if the labels hold a single class (AP and ROC AUC are then undefined).
    """
    labels = np.asarray(labels).astype(np.int64).reshape(-1)
    probs = np.asarray(probs, dtype=np.float64).reshape(-1)
    if labels.shape != probs.shape:
        raise ValueError(f"labels {labels.shape} and probs {probs.shape} must have the same length")
    if np.unique(labels).size < 2:
        raise ValueError(
            "the evaluation set holds a single class: AP/ROC AUC need both failures and "
            "successes; collect more rollouts or lower the negative downsampling"
        )
    return {
        "average_precision": float(skm.average_precision_score(labels, probs)),
        "roc_auc": float(skm.roc_auc_score(labels, probs)),
        "accuracy": float(skm.accuracy_score(labels, probs >= 0.5)),
        "brier": float(skm.brier_score_loss(labels, probs)),
        "ece": expected_calibration_error(labels, probs),
        "positive_rate": float(labels.mean()),
        "n": int(labels.size),
    }


@torch.no_grad()
def predict_proba(model: nn.Module, inputs: torch.Tensor, *, batch_size: int = 65536) -> torch.Tensor:
    """Failure probabilities ``sigmoid(model(x))`` in eval mode, in chunks.

    Args:
        model: a criticality network returning the failure logit.
        inputs: shape ``[N, in_features]``.
        batch_size: rows per forward pass.

    Returns:
        Probabilities, shape ``[N]`` (float32).
    """
    was_training = model.training
    model.eval()
    try:
        outs = [torch.sigmoid(model(chunk)) for chunk in inputs.split(batch_size)]
    finally:
        model.train(was_training)
    return torch.cat(outs) if outs else torch.zeros(0)


def _check_weights(weights: torch.Tensor | None, num: int, name: str) -> torch.Tensor:
    if weights is None:
        return torch.ones(num)
    weights = torch.as_tensor(weights, dtype=torch.float32).reshape(-1)
    if weights.numel() != num:
        raise ValueError(f"{name} has {weights.numel()} entries for {num} samples: give one weight per sample")
    if not bool((torch.isfinite(weights) & (weights >= 0)).all()) or float(weights.sum()) <= 0:
        raise ValueError(f"{name} must be finite, non-negative and not all zero")
    return weights


def _check_training_data(inputs: torch.Tensor, labels: torch.Tensor) -> None:
    if inputs.ndim != 2 or labels.ndim != 1 or inputs.shape[0] != labels.shape[0]:
        raise ValueError(
            f"inputs must be [N, D] and labels [N]; got {tuple(inputs.shape)} and "
            f"{tuple(labels.shape)}"
        )
    if not torch.isfinite(inputs).all():
        raise ValueError("inputs contain NaN or inf: clean the rollout records first")
    unique = torch.unique(labels)
    if not bool(((unique == 0) | (unique == 1)).all()):
        raise ValueError(f"labels must be 0 (success) or 1 (failure), found {unique.tolist()}")
    if unique.numel() < 2:
        raise ValueError(
            "the training labels hold a single class: a criticality model needs both "
            "failures (1) and successes (0); collect more rollouts"
        )


def fit_criticality(
    model: nn.Module,
    inputs: torch.Tensor,
    labels: torch.Tensor,
    *,
    config: FitConfig | None = None,
    val_inputs: torch.Tensor | None = None,
    val_labels: torch.Tensor | None = None,
    sample_weight: torch.Tensor | None = None,
    val_sample_weight: torch.Tensor | None = None,
) -> FitResult:
    r"""Train ``model`` with BCE and keep the epoch with the best validation score.

    With ``sample_weight`` the loss is :math:`\sum_i w_i \ell_i / \sum_i w_i`, whose minimiser
    at an input is the weighted label mean :math:`\sum w y / \sum w` (self-normalised).

    Args:
        model: a criticality network returning the failure logit (trained in place).
        inputs: training inputs ``[N, D]`` (float).
        labels: labels ``[N]`` in ``{0, 1}``.
        config: training settings (default :class:`FitConfig`).
        val_inputs: explicit validation inputs; default: a stratified ``val_fraction`` split.
        val_labels: explicit validation labels.
        sample_weight: non-negative per-sample weights ``[N]`` (default all 1); split with
            the inputs when no validation set is given.
        val_sample_weight: weights of an explicit validation set.

    Returns:
        :class:`FitResult` whose ``model`` holds the best epoch's weights.

    Raises:
        ValueError: on mismatched shapes, labels outside ``{0, 1}``, a single-class training
            set, or a validation set with one class.
    """
    config = config or FitConfig()
    inputs = torch.as_tensor(inputs, dtype=torch.float32)
    labels = torch.as_tensor(labels).float().reshape(-1)
    _check_training_data(inputs, labels)
    if (val_inputs is None) != (val_labels is None):
        raise ValueError("pass both val_inputs and val_labels, or neither")
    weights = _check_weights(sample_weight, len(labels), "sample_weight")
    if val_inputs is None:
        index = np.arange(len(labels))
        try:
            train_idx, val_idx = train_test_split(
                index, test_size=config.val_fraction, stratify=labels.numpy(),
                random_state=config.seed,
            )
        except ValueError as err:
            raise ValueError(
                f"cannot split {len(labels)} samples ({int(labels.sum())} failures) into "
                f"train/validation with both classes in each: {err}"
            ) from err
        train_x, train_y, train_w = inputs[train_idx], labels[train_idx], weights[train_idx]
        val_x, val_y, val_w = inputs[val_idx], labels[val_idx], weights[val_idx]
    else:
        train_x, train_y, train_w = inputs, labels, weights
        val_x = torch.as_tensor(val_inputs, dtype=torch.float32)
        val_y = torch.as_tensor(val_labels).float().reshape(-1)
        val_w = _check_weights(val_sample_weight, len(val_y), "val_sample_weight")
    if torch.unique(val_y).numel() < 2:
        raise ValueError(
            "the validation set holds a single class, so average precision is undefined: "
            "provide failures and successes in the validation data"
        )
    n_pos = float(train_y.sum())
    pos_weight = torch.tensor((len(train_y) - n_pos) / n_pos) if config.class_balanced else None
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight, reduction="none")
    optim_cls = torch.optim.AdamW if config.optimizer == "adamw" else torch.optim.Adam
    optimizer = optim_cls(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(config.seed)

    best_score, best_epoch, best_state, stale = -math.inf, -1, None, 0
    history: list[dict[str, float]] = []
    bar = tqdm(range(config.epochs), desc="criticality", disable=not config.progress, leave=False)
    for epoch in bar:
        model.train()
        order = torch.randperm(len(train_y), generator=generator)
        total, seen = 0.0, 0.0
        for batch in order.split(config.batch_size):
            batch_w = train_w[batch]
            loss = (loss_fn(model(train_x[batch]), train_y[batch]) * batch_w).sum() / batch_w.sum().clamp_min(1e-12)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += loss.item() * len(batch)
            seen += len(batch)
        val_probs = predict_proba(model, val_x).numpy()
        val_ap = float(skm.average_precision_score(val_y.numpy(), val_probs, sample_weight=val_w.numpy()))
        val_log_loss = float(skm.log_loss(val_y.numpy(), val_probs.astype(np.float64), sample_weight=val_w.numpy(),
                                          labels=[0, 1]))
        history.append({"epoch": epoch, "train_loss": total / seen, "val_average_precision": val_ap,
                        "val_log_loss": val_log_loss})
        bar.set_postfix(loss=f"{total / seen:.4f}", val_ap=f"{val_ap:.3f}")
        score = val_ap if config.select_by == "average_precision" else -val_log_loss
        if score > best_score:
            best_score, best_epoch, stale = score, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            stale += 1
            if config.patience is not None and stale >= config.patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    val_probs = predict_proba(model, val_x).numpy()
    val_metrics = criticality_metrics(val_y.numpy(), val_probs)
    return FitResult(model=model, best_epoch=best_epoch, val_metrics=val_metrics, history=history,
                     val_labels=val_y.numpy(), val_probs=val_probs)


def save_criticality(
    model: nn.Module, path: str | os.PathLike, *, metadata: dict[str, Any] | None = None
) -> Path:
    """Save weights, architecture config and JSON-like metadata atomically.

    Args:
        model: a network with a ``config`` dict (:class:`CriticalityMLP` and friends).
        path: destination file (``.pt``).
        metadata: plain data (numbers, strings, lists, dicts), e.g. validation metrics.

    Returns:
        The path written.
    """
    if not hasattr(model, "config"):
        raise ValueError("save_criticality needs a torchrl_crit criticality network (with .config)")
    payload = {
        "config": copy.deepcopy(model.config),
        "state_dict": model.state_dict(),
        "metadata": copy.deepcopy(metadata or {}),
    }
    return atomic_torch_save(payload, path)


def load_criticality(path: str | os.PathLike) -> tuple[nn.Module, dict[str, Any]]:
    """Load a checkpoint of :func:`save_criticality` with ``torch.load(weights_only=True)``.

    Args:
        path: the checkpoint file.

    Returns:
        ``(model, metadata)`` with the model in eval mode.
    """
    return criticality_from_checkpoint(torch.load(path, map_location="cpu", weights_only=True))


def criticality_from_checkpoint(payload: dict[str, Any]) -> tuple[nn.Module, dict[str, Any]]:
    """The model and metadata of a loaded :func:`save_criticality` payload (``config``, ``state_dict``, ``metadata``).

    Returns:
        ``(model, metadata)`` with the model in eval mode.
    """
    model = build_criticality_model(payload["config"])
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return model, payload.get("metadata", {})

