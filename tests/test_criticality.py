"""Criticality networks, presets, factored candidate scoring and the TensorDictModule."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_crit import (
    PRESETS,
    CandidateScorer,
    CriticalityMLP,
    CriticalityModule,
    ResidualCriticalityMLP,
    get_preset,
    keys,
    load_criticality,
    make_criticality_model,
    save_criticality,
    score_candidates_naive,
)


def _linear_shapes(model):
    return [(m.in_features, m.out_features) for m in model.modules() if isinstance(m, nn.Linear)]


def test_go2_preset_architecture():
    model = make_criticality_model("go2")
    assert _linear_shapes(model) == [(56, 256), (256, 256), (256, 2)]
    assert isinstance(model.hidden_layers[0], nn.ReLU)


def test_maniskill_preset_architecture():
    model = make_criticality_model("maniskill")
    assert _linear_shapes(model) == [(51, 512), (512, 512), (512, 512), (512, 512), (512, 2)]


def test_libero_preset_architecture():
    model = make_criticality_model("libero")
    assert isinstance(model, ResidualCriticalityMLP)
    assert len(model.blocks) == 4 and model.config["width"] == 128 and model.in_features == 92
    assert all(isinstance(b.body[0], nn.LayerNorm) for b in model.blocks)  # Pre-LN
    drops = [m.p for m in model.modules() if isinstance(m, nn.Dropout)]
    assert drops == [0.1] * 4


def test_robotwin_preset_architecture():
    model = make_criticality_model("robotwin")
    assert isinstance(model.input_norm, nn.LayerNorm) and model.input_norm.normalized_shape == (437,)
    assert _linear_shapes(model) == [(437, 512), (512, 512), (512, 256), (256, 128), (128, 1)]
    assert all(isinstance(m, nn.GELU) for m in model.hidden_layers if not isinstance(m, (nn.Linear, nn.Dropout)))
    assert {m.p for m in model.modules() if isinstance(m, nn.Dropout)} == {0.15}
    assert get_preset("robotwin").fit.class_balanced and get_preset("robotwin").fit.epochs == 200


def test_real_robot_preset_architecture():
    model = make_criticality_model("real_robot")
    assert _linear_shapes(model) == [(8, 32), (32, 1)]
    fit = get_preset("real_robot").fit
    assert (fit.epochs, fit.lr, fit.weight_decay, fit.batch_size, fit.patience) == (500, 3e-3, 6e-3, 16, 80)


def test_unknown_preset_lists_known():
    with pytest.raises(ValueError, match="known presets"):
        make_criticality_model("go3")


def test_two_class_head_equals_softmax():
    model = CriticalityMLP(5, (8,), head="two_class")
    x = torch.randn(10, 5)
    out = model.head(model.hidden_layers(model.input_linear(x)))
    torch.testing.assert_close(torch.sigmoid(model(x)), torch.softmax(out, -1)[:, 1])


@pytest.mark.parametrize("name", [n for n, p in PRESETS.items() if p.perturbation_dim > 0])
def test_factored_scoring_equals_naive_concatenation(name):
    torch.manual_seed(0)
    preset = get_preset(name)
    model = preset.build().eval()
    candidates = torch.rand(257, preset.perturbation_dim) * 2 - 1
    states = torch.randn(3, preset.state_dim)
    factored = CandidateScorer(model, candidates)
    naive = CandidateScorer(model, candidates, factored=False)
    assert factored.factored and not naive.factored
    torch.testing.assert_close(factored.logits(states), naive.logits(states), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(
        factored.logits(states), score_candidates_naive(model, states, candidates), rtol=1e-4, atol=1e-5
    )
    with torch.no_grad():  # inference: plain MLPs run the buffered plan
        torch.testing.assert_close(factored.logits(states), naive.logits(states), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(factored(states), naive(states), rtol=1e-4, atol=1e-5)
    assert factored._buffered
    # and both equal the model applied to each explicit pair
    pair = torch.cat([states[1], candidates[17]])
    assert factored.logits(states)[1, 17].item() == pytest.approx(model(pair[None]).item(), abs=1e-5)


def test_scorer_chunks_and_tracks_weight_updates():
    torch.manual_seed(0)
    model = make_criticality_model("go2").eval()
    candidates = torch.rand(100, 4)
    scorer = CandidateScorer(model, candidates, max_rows=250)  # 2 states per chunk
    states = torch.randn(7, 52)
    full = CandidateScorer(model, candidates).logits(states)
    torch.testing.assert_close(scorer.logits(states), full)
    with torch.no_grad():
        model.first_linear.weight.add_(0.1)  # the cached candidate projection must refresh
    torch.testing.assert_close(
        scorer.logits(states), score_candidates_naive(model, states, candidates), rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize("head,activation", [("logit", "gelu"), ("two_class", "tanh"), ("logit", "silu")])
@pytest.mark.parametrize("residual,depth", [(False, 0), (True, 1), (True, 2)])
def test_buffered_inference_matches_module(head, activation, residual, depth):
    torch.manual_seed(0)
    if residual:
        model = ResidualCriticalityMLP(9, width=16, num_blocks=2, block_depth=depth, head=head,
                                       activation=activation, dropout=0.2).eval()
    else:
        model = CriticalityMLP(9, (16, 8), head=head, activation=activation, dropout=0.2).eval()
    scorer = CandidateScorer(model, torch.rand(33, 3))
    states = torch.randn(4, 6)
    with torch.no_grad():
        buffered = scorer.logits(states)
        again = scorer.logits(states)  # reused workspace gives the same answer
    assert scorer._buffered
    torch.testing.assert_close(buffered, score_candidates_naive(model, states, scorer.candidates),
                               rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(again, buffered)


def test_scorer_falls_back_when_first_layer_is_normalised():
    model = CriticalityMLP(10, (16,), input_layernorm=True).eval()
    scorer = CandidateScorer(model, torch.rand(5, 3))
    assert not scorer.factored
    assert scorer(torch.randn(2, 7)).shape == (2, 5)


def test_scorer_rejects_bad_shapes():
    model = make_criticality_model("go2")
    with pytest.raises(ValueError, match="state_dim"):
        CandidateScorer(model, torch.rand(10, 4)).logits(torch.randn(2, 50))
    with pytest.raises(ValueError, match="K > 0"):
        CandidateScorer(model, torch.rand(0, 4))
    with pytest.raises(ValueError, match="expects"):
        model(torch.zeros(1, 55))


def test_module_keys_default_and_override():
    module = CriticalityModule.from_preset("libero")
    assert module.in_keys == [keys.CRITICALITY_INPUT]
    assert module.out_keys == [keys.CRITICALITY_LOGIT, keys.CRITICALITY]
    td = module(TensorDict({keys.CRITICALITY_INPUT: torch.randn(4, 92)}, batch_size=[4]))
    torch.testing.assert_close(td[keys.CRITICALITY], torch.sigmoid(td[keys.CRITICALITY_LOGIT]))
    custom = CriticalityModule(module.model, in_keys=["s0"], out_keys=["l", "c"])
    td = custom(TensorDict({"s0": torch.randn(2, 92)}, batch_size=[2]))
    assert set(td.keys()) == {"s0", "l", "c"}


def test_save_load_round_trip(tmp_path):
    model = make_criticality_model("maniskill").eval()
    path = save_criticality(model, tmp_path / "crit.pt", metadata={"val_ap": 0.5, "round": 1})
    loaded, meta = load_criticality(path)
    x = torch.randn(3, 51)
    torch.testing.assert_close(loaded(x), model(x))
    assert meta == {"val_ap": 0.5, "round": 1}
    assert list(tmp_path.iterdir()) == [path]  # no temp file left behind
