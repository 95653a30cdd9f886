"""Training the criticality model: learns, selects by validation AP, validates input."""

import numpy as np
import pytest
import torch
from sklearn import metrics as skm

from torchrl_crit import (
    CriticalityMLP,
    FitConfig,
    criticality_metrics,
    expected_calibration_error,
    fit_criticality,
    make_criticality_model,
    predict_proba,
)


def _problem(n=3000, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 6, generator=g)
    p = torch.sigmoid(4 * (x[:, 0] + x[:, 1] ** 2 - 2.5))  # rare, nonlinear failure region
    y = torch.bernoulli(p, generator=g)
    return x, y, p


def test_fit_learns_and_keeps_best_val_ap():
    x, y, p = _problem()
    torch.manual_seed(0)
    model = CriticalityMLP(6, (32, 32))
    config = FitConfig(epochs=30, batch_size=128, lr=3e-3, optimizer="adamw", progress=False)
    result = fit_criticality(model, x, y, config=config)
    aps = [h["val_average_precision"] for h in result.history]
    assert result.best_epoch == int(np.argmax(aps))
    assert result.val_metrics["average_precision"] == pytest.approx(max(aps), abs=1e-9)
    x_test, y_test, p_test = _problem(4000, seed=1)
    probs = predict_proba(model, x_test).numpy()
    ap_test = skm.average_precision_score(y_test.numpy(), probs)
    ap_oracle = skm.average_precision_score(y_test.numpy(), p_test.numpy())
    assert ap_test > 0.8 * ap_oracle, (ap_test, ap_oracle)


def test_fit_class_balanced_and_early_stopping():
    x, y, _ = _problem(1500)
    model = make_criticality_model("real_robot", in_features=6)
    config = FitConfig(epochs=200, batch_size=64, lr=3e-3, optimizer="adamw", class_balanced=True,
                       patience=5, progress=False)
    result = fit_criticality(model, x, y, config=config)
    assert len(result.history) < 200  # stopped early
    assert len(result.history) - 1 - result.best_epoch == 5


def test_fit_is_reproducible():
    x, y, _ = _problem(800)
    config = FitConfig(epochs=3, batch_size=64, progress=False, seed=3)
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        model = CriticalityMLP(6, (16,))
        fit_criticality(model, x, y, config=config)
        outs.append(predict_proba(model, x))
    torch.testing.assert_close(outs[0], outs[1])


def test_metrics_match_sklearn():
    rng = np.random.default_rng(0)
    y = rng.random(500) < 0.2
    probs = np.clip(y * 0.3 + rng.random(500) * 0.7, 0, 1)
    m = criticality_metrics(y, probs)
    assert m["average_precision"] == pytest.approx(skm.average_precision_score(y, probs))
    assert m["roc_auc"] == pytest.approx(skm.roc_auc_score(y, probs))
    assert m["brier"] == pytest.approx(skm.brier_score_loss(y, probs))
    assert 0 <= m["ece"] <= 1


def test_ece_concrete():
    # bin [0.2, 0.3): mean p 0.25, mean y 0.5 (2 samples); bin [0.9, 1): p 0.9, y 1 (1 sample)
    ece = expected_calibration_error(np.array([0, 1, 1]), np.array([0.25, 0.25, 0.9]))
    assert ece == pytest.approx((2 * 0.25 + 1 * 0.1) / 3)


def test_one_class_validation_set_raises():
    x, y, _ = _problem(200)
    val_x, val_y = torch.randn(20, 6), torch.zeros(20)
    with pytest.raises(ValueError, match="validation set holds a single class"):
        fit_criticality(CriticalityMLP(6, (8,)), x, y, val_inputs=val_x, val_labels=val_y,
                        config=FitConfig(epochs=1, progress=False))
    with pytest.raises(ValueError, match="single class"):
        criticality_metrics(np.zeros(5), np.random.rand(5))


@pytest.mark.parametrize(
    "x,y,match",
    [
        (torch.randn(10, 6), torch.zeros(10), "single class"),
        (torch.randn(10, 6), torch.full((10,), 2.0), "0 \\(success\\) or 1"),
        (torch.randn(10, 6), torch.zeros(9), "must be \\[N, D\\]"),
        (torch.full((10, 6), float("nan")), torch.arange(10) % 2, "NaN"),
    ],
)
def test_bad_training_data(x, y, match):
    with pytest.raises(ValueError, match=match):
        fit_criticality(CriticalityMLP(6, (8,)), x, y, config=FitConfig(epochs=1, progress=False))


def test_too_few_failures_for_split():
    x = torch.randn(50, 6)
    y = torch.zeros(50)
    y[0] = 1
    with pytest.raises(ValueError, match="train/validation"):
        fit_criticality(CriticalityMLP(6, (8,)), x, y, config=FitConfig(epochs=1, progress=False))
