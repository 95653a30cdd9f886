"""Routing threshold sweep: concrete values, weights, ties, errors."""

import math

import pytest
import torch

from torchrl_crit import DEFAULT_THRESHOLDS, route, sweep_routing_threshold


def test_sweep_concrete():
    crit = torch.tensor([0.05, 0.2, 0.6, 0.9])
    base = torch.tensor([0, 0, 1, 1])
    fine = torch.tensor([1, 0, 0, 1])
    sweep = sweep_routing_threshold(crit, base, fine, thresholds=[0.0, 0.1, 0.5, 1.0])
    # tau=0: fine -> [1,0,0,1] = .5; tau=.1: [0,0,0,1] = .25; tau=.5: same .25; tau=1: base .5
    assert sweep.failure_rates == pytest.approx((0.5, 0.25, 0.25, 0.5))
    assert sweep.tau == 0.1  # smallest of the tied minimisers
    assert sweep.finetuned_share == pytest.approx((1.0, 0.75, 0.5, 0.0))
    assert sweep.base_failure_rate == 0.5 and sweep.finetuned_failure_rate == 0.5


def test_sweep_weighted_matches_is_estimate():
    crit = torch.tensor([0.9, 0.1])
    log_w = torch.log(torch.tensor([0.1, 1.9], dtype=torch.float64))
    sweep = sweep_routing_threshold(crit, [1, 0], [0, 1], log_w, thresholds=[0.0, 0.5, 1.0])
    assert sweep.failure_rates == pytest.approx((1.9 / 2, 0.0, 0.1 / 2))
    assert sweep.tau == 0.5


def test_default_grid_and_tau_zero_always_finetuned():
    assert DEFAULT_THRESHOLDS[0] == 0.0 and DEFAULT_THRESHOLDS[-1] == 1.0 and len(DEFAULT_THRESHOLDS) == 21
    assert route(torch.tensor([0.0, 0.3]), 0.0).all()
    sweep = sweep_routing_threshold([0.2, 0.4], [1, 1], [0, 0])
    assert sweep.tau == 0.0 and sweep.failure_rate == 0.0
    assert math.isclose(sum(sweep.as_dict()["failure_rates"]), sum(sweep.failure_rates))


@pytest.mark.parametrize(
    "args,match",
    [
        (([], [], []), "empty"),
        (([0.1, 0.2], [0], [0, 1]), "one entry per episode"),
        (([float("nan")], [0], [1]), "NaN"),
    ],
)
def test_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        sweep_routing_threshold(*args)
