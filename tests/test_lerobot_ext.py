"""LeRobot integration on real LeRobotDatasets built locally (several tasks, state + image)."""

import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

pytest.importorskip("lerobot")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_ext.hub import push_curated_dataset, write_curated_dataset  # noqa: E402
from lerobot_ext.initial_state import extract_initial_states  # noqa: E402
from lerobot_ext.sampler import WeightedEpisodeSampler  # noqa: E402
from lerobot_ext.selection import (  # noqa: E402
    MANIFEST_NAME,
    RoboTwinConfig,
    Selection,
    SelectionConfig,
    audit_seed_disjoint,
    demonstration_proposal,
    failure_density,
    random_selection,
    robotwin_priorities,
    robotwin_selection,
    select_demonstrations,
)
from lerobot_ext.weighting import CritSampleWeighter  # noqa: E402
from torchrl_crit.core.proposal import ProposalConfig  # noqa: E402

TASKS = ["pick the cube", "place the cube", "push the button"]
FRAMES = 6


def build_dataset(root: Path, episodes: int = 12, repo_id: str = "local/crit_toy", image: bool = True,
                  image_size: int = 16) -> LeRobotDataset:
    features = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    if image:
        features["observation.images.cam"] = {"dtype": "image", "shape": (3, image_size, image_size),
                                              "names": ["channels", "height", "width"]}
    ds = LeRobotDataset.create(repo_id=repo_id, root=root, fps=10, use_videos=False, features=features)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        s0 = np.concatenate([[ep], rng.random(5)]).astype(np.float32)  # env state: first dim = episode id
        for f in range(FRAMES):
            frame = {
                "observation.state": rng.random(4, dtype=np.float32),
                "observation.environment_state": s0 + f,  # only frame 0 holds s0
                "action": rng.random(2, dtype=np.float32),
                "task": TASKS[ep % len(TASKS)],
            }
            if image:
                frame["observation.images.cam"] = rng.random((3, image_size, image_size), dtype=np.float32)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(repo_id, root=root)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_dataset(tmp_path_factory.mktemp("lr") / "toy")


# -- initial states ----------------------------------------------------------------------------
def test_initial_states_from_first_frame(dataset):
    pool = extract_initial_states(dataset)
    assert pool.source == "observation.environment_state"
    assert len(pool) == 12 and pool.task[:3] == TASKS
    first = dataset.hf_dataset[0]["observation.environment_state"]
    torch.testing.assert_close(pool.states[0], torch.as_tensor(first))
    assert pool.states[:, 0].tolist() == list(range(12))  # the first frame of every episode
    padded = extract_initial_states(dataset, feature="observation.state", pad_to=92)
    assert padded.states.shape == (12, 92) and (padded.states[:, 4:] == 0).all()


def test_initial_states_errors_and_table(dataset):
    with pytest.raises(ValueError, match="observation.environment_state"):
        extract_initial_states(dataset, feature="observation.sim_state")
    table = {e: np.full(3, e) for e in range(12)}
    pool = extract_initial_states(dataset, table=table)
    assert pool.source == "table" and pool.states[5].tolist() == [5.0, 5.0, 5.0]
    with pytest.raises(ValueError, match="no entry"):
        extract_initial_states(dataset, table={0: [1.0]})
    with pytest.raises(ValueError, match="padded dimension"):
        extract_initial_states(dataset, pad_to=3)


# -- selection ---------------------------------------------------------------------------------
def test_q_matches_formula_with_stratification():
    scores = torch.tensor([0.1, 0.9, 0.5, 0.2, 0.2, 0.8], dtype=torch.float64)
    tasks = ["a", "a", "a", "b", "b", "b"]
    q = demonstration_proposal(scores, tasks, proposal=ProposalConfig(epsilon=0.2))
    # task a: q_a = 0.2/3 + 0.8 * c / 1.5 ; weight N_a / N = 1/2
    expected_a = 0.5 * (0.2 / 3 + 0.8 * scores[:3] / 1.5)
    expected_b = 0.5 * (0.2 / 3 + 0.8 * scores[3:] / 1.2)
    torch.testing.assert_close(q, torch.cat([expected_a, expected_b]))
    flat = demonstration_proposal(scores, tasks, proposal=ProposalConfig(epsilon=0.2), stratify=False)
    torch.testing.assert_close(flat, 0.2 / 6 + 0.8 * scores / scores.sum())
    # a defensive share over uniform demos is more floor: 0.1 + 0.1 of P_tau = P
    defensive = demonstration_proposal(scores, tasks, proposal=ProposalConfig(epsilon=0.1, defensive_weight=0.1))
    torch.testing.assert_close(defensive, q)


def test_selection_frequencies_and_task_shares(dataset):
    pool = extract_initial_states(dataset)
    scores = torch.linspace(0.05, 0.95, 12, dtype=torch.float64)
    sel = select_demonstrations(pool, scores, SelectionConfig(num_demos=30_000, seed=1))
    q = demonstration_proposal(scores, pool.task, proposal=ProposalConfig(epsilon=0.1))
    counts = np.zeros(12)
    counts[sel.episode_index] = sel.multiplicity
    # stratification: every task gets its share (1/3) of the draws exactly
    for t in range(3):
        assert counts[t::3].sum() == 10_000
        expected = (q[t::3] / q[t::3].sum()).numpy() * 10_000
        assert stats.chisquare(counts[t::3], expected).pvalue > 0.001
    torch.testing.assert_close(torch.as_tensor(sel.q), q[sel.episode_index])
    torch.testing.assert_close(torch.as_tensor(sel.weight), (1 / 12) / q[sel.episode_index])
    again = select_demonstrations(pool, scores, SelectionConfig(num_demos=30_000, seed=1))
    assert np.array_equal(again.multiplicity, sel.multiplicity)


def test_selection_with_a_model_and_without_replacement(dataset):
    from torchrl_crit import make_criticality_model

    pool = extract_initial_states(dataset, pad_to=92)
    model = make_criticality_model("libero").eval()
    sel = select_demonstrations(pool, lambda s: torch.sigmoid(model(s)),
                                SelectionConfig(num_demos=9, replacement=False))
    assert (sel.multiplicity == 1).all() and len(sel.episode_index) == 9
    with pytest.raises(ValueError, match="without replacement"):
        select_demonstrations(pool, torch.rand(12), SelectionConfig(num_demos=13, replacement=False))
    control = random_selection(pool, 9, seed=0)
    assert control.arm == "random" and len(set(control.episode_index.tolist())) == 9


def test_robotwin_scoring_properties(dataset):
    pool = extract_initial_states(dataset)
    failed_states = pool.states[[0, 1]] + 0.01  # failures right next to episodes 0 and 1
    failed_tasks = [pool.task[0], pool.task[1]]
    density = failure_density(pool.states, pool.task, failed_states, failed_tasks, n_neighbors=1)
    assert density[0] == 1.0 and density[1] == 1.0  # closest demo of its task
    assert density[2::3].abs().sum() == 0  # the task without failures
    config = RoboTwinConfig(num_demos=3000, seed=0)
    score = torch.linspace(0, 1, 12, dtype=torch.float64)
    priority = robotwin_priorities(score, pool.task, config)
    assert (priority >= 1).all() and (priority <= 1 + config.strength).all()
    for t in range(3):
        assert priority[t::3].max() / priority[t::3].min() <= config.max_weight_ratio + 1e-9
    sel = robotwin_selection(pool, torch.rand(12, generator=torch.Generator().manual_seed(0)),
                             failed_states, failed_tasks, config)
    q = np.zeros(12)
    q[sel.episode_index] = sel.q
    for t in range(3):  # uniform floor: q_t(i) >= 0.35 / N_t inside every bucket
        q_t = q[t::3] / q[t::3].sum()
        assert (q_t >= 0.35 / 4 - 1e-12).all()
    assert sel.replay_fraction == 0.1 and sel.arm == "robotwin"


def test_manifest_round_trip(tmp_path, dataset):
    pool = extract_initial_states(dataset)
    sel = select_demonstrations(pool, torch.rand(12), SelectionConfig(num_demos=20), dataset=dataset)
    path = sel.save(tmp_path / MANIFEST_NAME)
    back = Selection.load(path)
    assert np.array_equal(back.episode_index, sel.episode_index)
    assert np.array_equal(back.multiplicity, sel.multiplicity)
    np.testing.assert_allclose(back.q, sel.q)
    assert back.s0_hash == sel.s0_hash and back.source["repo_id"] == "local/crit_toy"
    assert back.source["revision"] and back.config["num_demos"] == 20
    with pytest.raises(ValueError, match="manifest"):
        (tmp_path / "bad.json").write_text(json.dumps({"format": "x"}))
        Selection.load(tmp_path / "bad.json")


def test_audit_fails_loudly_on_overlap():
    audit_seed_disjoint([("t", 1), ("t", 2)], [("t", 3), ("u", 1)])
    with pytest.raises(ValueError, match="both the training and the evaluation"):
        audit_seed_disjoint([("t", 1), ("t", 2)], [("t", 2)])


# -- curated dataset and hub -------------------------------------------------------------------
def test_curated_dataset_loads_with_manifest_and_card(tmp_path, dataset):
    pool = extract_initial_states(dataset)
    sel = select_demonstrations(pool, torch.linspace(0, 1, 12), SelectionConfig(num_demos=6, replacement=False),
                                dataset=dataset)
    out = tmp_path / "curated"
    curated = write_curated_dataset(dataset, sel, out, repo_id="local/crit_toy_curated")
    reloaded = LeRobotDataset("local/crit_toy_curated", root=out)
    assert reloaded.meta.total_episodes == len(sel.episode_index) == 6
    assert reloaded.num_frames == 6 * FRAMES
    # the curated episodes are the selected ones, in order, with the same s0
    cur_pool = extract_initial_states(reloaded)
    assert cur_pool.hashes() == sel.s0_hash
    manifest = Selection.load(out / "meta" / MANIFEST_NAME)
    assert manifest.curated_episode_index.tolist() == list(range(6))
    assert "criticality" in (out / "README.md").read_text()
    assert curated.meta.total_episodes == 6
    with pytest.raises(ValueError, match="exists"):
        write_curated_dataset(dataset, sel, out, repo_id="x/y")
    assert not list(tmp_path.glob(".*partial"))
    # normalisation stats: the source's by default (finetuning keeps the base policy's scaling)
    source_state = dataset.meta.stats["observation.state"]["mean"]
    np.testing.assert_allclose(reloaded.meta.stats["observation.state"]["mean"], source_state)
    subset = write_curated_dataset(dataset, sel, tmp_path / "subset", repo_id="local/sub", stats="subset")
    assert not np.allclose(subset.meta.stats["observation.state"]["mean"], source_state)
    with pytest.raises(ValueError, match="stats must be"):
        write_curated_dataset(dataset, sel, tmp_path / "bad", repo_id="local/bad", stats="mean")
    with pytest.raises(ValueError, match="is the source dataset's.*_crit"):  # would overwrite the source
        write_curated_dataset(dataset, sel, tmp_path / "same", repo_id=dataset.repo_id)
    assert not (tmp_path / "same").exists() and not list(tmp_path.glob(".*partial"))


def test_push_uses_env_token_and_lerobot_push(tmp_path, dataset, monkeypatch):
    pool = extract_initial_states(dataset)
    sel = random_selection(pool, 4, dataset=dataset)
    curated = write_curated_dataset(dataset, sel, tmp_path / "c", repo_id="someone/crit_toy_curated")
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.delenv("HUGGING_FACE_HUB_TOKEN", raising=False)
    with pytest.raises(RuntimeError, match="HF_TOKEN"):
        push_curated_dataset(curated)
    calls = []
    import huggingface_hub

    def record(name):
        def fn(self, *args, **kwargs):
            calls.append((name, kwargs))
            return huggingface_hub.hf_api.RepoUrl("https://huggingface.co/datasets/someone/crit_toy_curated") \
                if name == "create_repo" else None
        return fn

    for name in ("create_repo", "upload_folder", "upload_large_folder", "create_branch", "create_tag",
                 "delete_tag"):
        monkeypatch.setattr(huggingface_hub.HfApi, name, record(name))
    cards = []
    monkeypatch.setattr(huggingface_hub.RepoCard, "push_to_hub",
                        lambda self, **kw: cards.append((str(self), kw)))
    secret = "hf_test_secret_token_123"
    monkeypatch.setenv("HF_TOKEN", secret)
    push_curated_dataset(curated, private=True)
    names = [c[0] for c in calls]
    assert "create_repo" in names and any(n.startswith("upload") for n in names)
    create = dict(calls)["create_repo"]
    assert create.get("repo_id") == "someone/crit_toy_curated" and create.get("private") is True
    assert cards and "arm: **random**" in cards[0][0]  # the selection card is what the hub gets
    for path in (tmp_path / "c").rglob("*"):
        if path.is_file():
            assert secret.encode() not in path.read_bytes(), path


# -- training sampler and weighter -------------------------------------------------------------
def _sampler(**kwargs):
    starts = [0, 10, 20, 30]
    ends = [10, 20, 30, 40]
    return WeightedEpisodeSampler(starts, ends, **kwargs)


def test_weighted_sampler_frequencies_and_replay():
    s = _sampler(episode_weights={0: 1.0, 2: 3.0}, seed=0)
    counts = np.zeros(4)
    for _ in range(200):
        for i in s:
            counts[i // 10] += 1
    assert counts[1] == 0 and counts[3] == 0
    assert stats.chisquare(counts[[0, 2]], np.array([0.25, 0.75]) * counts.sum()).pvalue > 0.001
    replay = _sampler(episode_weights={0: 1.0}, replay_fraction=0.2, seed=0)
    counts = np.zeros(4)
    for _ in range(300):
        for i in replay:
            counts[i // 10] += 1
    expected = np.array([0.8 + 0.05, 0.05, 0.05, 0.05]) * counts.sum()
    assert stats.chisquare(counts, expected).pvalue > 0.001


def test_weighted_sampler_is_resumable_and_respects_drops():
    a = _sampler(episode_weights={0: 1.0, 1: 1.0}, seed=3, drop_n_last_frames=4)
    first = list(a)
    assert all((i % 10) < 6 for i in first)  # last 4 frames of each episode never drawn
    epoch1 = list(a)
    b = _sampler(episode_weights={0: 1.0, 1: 1.0}, seed=3, drop_n_last_frames=4)
    b.load_state_dict({"epoch": 1, "start_index": 5})
    assert list(b) == epoch1[5:]
    c = _sampler(episode_weights={0: 1.0, 1: 1.0}, seed=3, drop_n_last_frames=4)
    assert list(c) == first  # (seed, epoch) determines the order
    with pytest.raises(ValueError, match="nothing to sample"):
        _sampler(episode_weights={})
    with pytest.raises(ValueError, match="does not have"):
        _sampler(episode_weights={9: 1.0})


def test_crit_sample_weighter_values():
    w = CritSampleWeighter({0: 2.0, 1: 0.0}, {0: 10, 1: 10, 2: 20}, replay_fraction=0.1)
    weights, _ = w.compute_batch_weights({"episode_index": torch.tensor([0, 1, 2])})
    m_bar = (2.0 * 10) / 40
    torch.testing.assert_close(weights, torch.tensor([0.9 * 2.0 / m_bar + 0.1, 0.1, 0.1]))


# -- routed policy ------------------------------------------------------------------------------
def _tiny_act(seed):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    torch.manual_seed(seed)
    cfg = ACTConfig(
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
                        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(6,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        chunk_size=4, n_action_steps=4, dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu")
    return ACTPolicy(cfg).eval()


def _threshold_model():
    """C(s0) = sigmoid(10 (s0[0] - 0.5)): states with first entry > 0.5 are critical."""
    from torchrl_crit import CriticalityMLP

    model = CriticalityMLP(6, (1,), head="logit")
    with torch.no_grad():
        model.input_linear.weight.zero_()
        model.input_linear.weight[0, 0] = 1.0
        model.input_linear.bias.zero_()
        model.head.weight.fill_(10.0)
        model.head.bias.fill_(-5.0)
    return model.eval()


def test_routed_policy_decisions_queues_and_round_trip(tmp_path):
    from lerobot_ext.policies.crit_routed.modeling_crit_routed import (
        CritRoutedConfig,
        CritRoutedPolicy,
    )

    base, fine = _tiny_act(0), _tiny_act(1)
    policy = CritRoutedPolicy(CritRoutedConfig(tau=0.5, state_feature="observation.environment_state"),
                              base_policy=base, finetuned_policy=fine, criticality=_threshold_model())
    env_state = torch.zeros(3, 6)
    env_state[:, 0] = torch.tensor([0.1, 0.9, 0.45])
    batch = {"observation.state": torch.randn(3, 4), "observation.environment_state": env_state}
    policy.reset()
    actions = [policy.select_action(batch) for _ in range(6)]
    assert policy.use_finetuned.tolist() == [False, True, False]
    # routed actions equal each policy's own actions for its envs, queues unmixed over a chunk
    base.reset(), fine.reset()
    ref_base = [base.select_action(batch) for _ in range(6)]
    ref_fine = [fine.select_action(batch) for _ in range(6)]
    for a, rb, rf in zip(actions, ref_base, ref_fine):
        torch.testing.assert_close(a[[0, 2]], rb[[0, 2]])
        torch.testing.assert_close(a[1], rf[1])
    # the decision is made once per episode: a later state does not change it
    later = {**batch, "observation.environment_state": torch.ones(3, 6)}
    policy.select_action(later)
    assert policy.use_finetuned.tolist() == [False, True, False]
    policy.reset()
    policy.select_action(later)
    assert policy.use_finetuned.all()
    # save / load
    policy.save_pretrained(tmp_path / "routed")
    loaded = CritRoutedPolicy.from_pretrained(tmp_path / "routed")
    assert loaded.config.tau == 0.5 and loaded.config.base_type == "act"
    loaded.reset(), policy.reset()
    torch.testing.assert_close(loaded.select_action(batch), policy.select_action(batch))


_STOCK_FACTORY = """
import sys
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
assert not any(m.startswith("lerobot_ext") for m in sys.modules)  # nothing of ours imported by hand
register_third_party_plugins()  # what lerobot-eval / lerobot-train do first
config = PreTrainedConfig.from_pretrained(sys.argv[1])  # what --policy.path=<dir> does
policy = get_policy_class(config.type).from_pretrained(sys.argv[1], config=config)
print("RESOLVED", type(policy).__module__, type(policy).__name__, config.tau, config.base_type)
"""


def test_stock_lerobot_factory_resolves_a_saved_crit_routed_policy(tmp_path):
    """LeRobot's own plugin discovery and factory, in a fresh process, load ``crit_routed``."""
    import subprocess
    import sys

    from lerobot_ext.policies.crit_routed.modeling_crit_routed import (
        CritRoutedConfig,
        CritRoutedPolicy,
    )

    policy = CritRoutedPolicy(CritRoutedConfig(tau=0.3, state_feature="observation.environment_state"),
                              base_policy=_tiny_act(0), finetuned_policy=_tiny_act(1), criticality=_threshold_model())
    policy.save_pretrained(tmp_path / "routed")
    result = subprocess.run([sys.executable, "-c", _STOCK_FACTORY, str(tmp_path / "routed")], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    resolved = [line.split()[1:] for line in result.stdout.splitlines() if line.startswith("RESOLVED")]
    assert resolved == [["lerobot_ext.policies.crit_routed.modeling_crit_routed", "CritRoutedPolicy", "0.3", "act"]]


def test_tau_per_suite():
    from lerobot_ext.policies.crit_routed.modeling_crit_routed import tau_per_suite

    sweeps = tau_per_suite({
        "libero_10": {"criticality": [0.95, 0.2], "base_failed": [1, 0], "finetuned_failed": [0, 1]},
        "libero_goal": {"criticality": [0.1, 0.3], "base_failed": [1, 1], "finetuned_failed": [0, 0]},
    }, thresholds=[0.0, 0.5, 0.9, 1.0])
    assert sweeps["libero_10"].tau == 0.5 and sweeps["libero_10"].failure_rate == 0.0
    assert sweeps["libero_goal"].tau == 0.0


# -- lerobot-crit-train end to end ---------------------------------------------------------------
@pytest.mark.slow
def test_lerobot_crit_train_with_act_follows_manifest_weights(tmp_path):
    import subprocess
    import sys

    source = build_dataset(tmp_path / "src", episodes=6, repo_id="local/crit_src", image=False)
    pool = extract_initial_states(source)
    sel = select_demonstrations(pool, torch.tensor([0.01, 0.01, 0.9, 0.9, 0.5, 0.01]),
                                SelectionConfig(num_demos=40, proposal=ProposalConfig(epsilon=0.05), stratify=False, seed=0), dataset=source)
    curated_root = tmp_path / "curated"
    write_curated_dataset(source, sel, curated_root, repo_id="local/crit_curated")
    trace = tmp_path / "trace.txt"
    cmd = [
        sys.executable, "-m", "lerobot_ext.train",
        "--dataset.repo_id=local/crit_curated", f"--dataset.root={curated_root}",
        "--policy.type=act", "--policy.dim_model=16", "--policy.n_heads=2", "--policy.dim_feedforward=32",
        "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.use_vae=false",
        "--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.pretrained_backbone_weights=null",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
        "--batch_size=8", "--steps=20", "--num_workers=0", "--save_freq=20", "--log_freq=5",
        f"--output_dir={tmp_path / 'out'}", f"--crit.trace={trace}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (tmp_path / "out" / "checkpoints").exists()
    frames = np.array([int(x) for x in trace.read_text().split()])
    assert len(frames) >= 100  # 20 steps of 8 over 18-frame epochs (last batch of an epoch is short)
    curated = LeRobotDataset("local/crit_curated", root=curated_root)
    episode = np.searchsorted(np.asarray(curated.meta.episodes["dataset_to_index"]), frames, side="right")
    counts = np.bincount(episode, minlength=curated.meta.total_episodes)
    expected = sel.multiplicity / sel.multiplicity.sum()  # equal lengths: frames follow multiplicity
    assert stats.chisquare(counts, expected * counts.sum()).pvalue > 0.001
    heavy = int(np.argmax(sel.multiplicity))
    assert counts[heavy] == counts.max() or math.isclose(counts[heavy], counts.max(), abs_tol=3)
    # plain lerobot-train works on the curated dataset too
    plain = [sys.executable, "-m", "lerobot.scripts.lerobot_train",
             *[c for c in cmd[3:] if not c.startswith(("--crit.", "--output_dir", "--steps"))],
             "--steps=2", f"--output_dir={tmp_path / 'plain'}"]
    result = subprocess.run(plain, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]


@pytest.mark.slow
def test_lerobot_crit_train_with_tiny_smolvla_and_sample_weighting(tmp_path):
    """SmolVLA runs offline with a tiny local backbone; the crit SampleWeighter is used."""
    import subprocess
    import sys

    pytest.importorskip("transformers")
    from tiny_smolvlm import build_tiny_smolvlm

    vlm = build_tiny_smolvlm(tmp_path / "vlm")
    source = build_dataset(tmp_path / "src", episodes=6, repo_id="local/smol_src", image=True, image_size=64)
    sel = select_demonstrations(extract_initial_states(source), torch.tensor([0.01, 0.01, 0.9, 0.9, 0.5, 0.01]),
                                SelectionConfig(num_demos=40, stratify=False), dataset=source)
    write_curated_dataset(source, sel, tmp_path / "cur", repo_id="local/smol_cur")
    trace = tmp_path / "trace.txt"
    cmd = [
        sys.executable, "-m", "lerobot_ext.train", "--dataset.repo_id=local/smol_cur",
        f"--dataset.root={tmp_path / 'cur'}", "--policy.type=smolvla", f"--policy.vlm_model_name={vlm}",
        "--policy.load_vlm_weights=false", "--policy.chunk_size=10", "--policy.n_action_steps=10",
        "--policy.resize_imgs_with_padding=[64,64]", "--policy.num_steps=2", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--wandb.enable=false", "--batch_size=4", "--steps=4", "--num_workers=0",
        "--save_freq=4", "--log_freq=1", f"--output_dir={tmp_path / 'out'}", f"--crit.trace={trace}",
        "--sample_weighting.type=crit",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    assert "Creating sample weighter: crit" in log
    assert len(trace.read_text().split()) >= 16
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    checkpoint = next((tmp_path / "out" / "checkpoints").glob("*/pretrained_model"))
    assert SmolVLAPolicy.from_pretrained(checkpoint) is not None


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0])
def test_weighted_sampler_rejects_non_finite_or_negative_weights_at_construction(bad):
    with pytest.raises(ValueError, match="finite and >= 0"):
        WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={0: 1.0, 1: bad})


def test_sample_weighting_names_the_policies_it_needs():
    """--sample_weighting.type=crit on a policy without per-sample losses (ACT) says so, not a TypeError mid-step."""
    from lerobot_ext.weighting import check_per_sample_loss

    class NoReduction:  # ACTPolicy.forward(batch)
        def forward(self, batch):
            return batch

    class PerSample:  # SmolVLA / pi0: forward(batch, noise=None, time=None, reduction="mean")
        def forward(self, batch, noise=None, time=None, reduction="mean"):
            return batch

    check_per_sample_loss(PerSample())
    with pytest.raises(ValueError, match=r"NoReduction\.forward does not.*Drop the flag"):
        check_per_sample_loss(NoReduction())


def test_lerobot_crit_train_help_lists_the_crit_flags():
    result = subprocess.run([sys.executable, "-m", "lerobot_ext.train", "--help"], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    for flag in ("--crit.manifest", "--crit.replay_fraction", "--crit.trace", "--sample_weighting.type=crit"):
        assert flag in result.stdout, flag
    assert "--dataset.repo_id" in result.stdout  # lerobot-train's own options follow


# -- selection arms and manifests (#22 item 5) ----------------------------------------------------
def test_random_arm_is_stratified_like_the_guided_arm(dataset):
    pool = extract_initial_states(dataset)  # 12 demos, 3 tasks of 4
    for seed in range(6):
        control = random_selection(pool, 6, seed=seed)
        guided = select_demonstrations(pool, torch.rand(12, dtype=torch.float64),
                                       SelectionConfig(num_demos=6, replacement=False, seed=seed))
        per_task = Counter(control.task)
        assert per_task == Counter(guided.task) == Counter({t: 2 for t in TASKS})  # 6 / 3 tasks: 2 each, both arms
        assert np.allclose(control.weight, 1.0)
    flat = random_selection(pool, 6, seed=0, stratify=False)
    assert flat.config["stratify"] is False and len(flat.episode_index) == 6


def test_split_remainder_goes_to_random_tasks(dataset):
    pool = extract_initial_states(dataset)  # 3 equal tasks: 7 = 2 + 2 + 2 + one extra
    extra = Counter()
    for seed in range(60):
        counts = Counter(random_selection(pool, 7, seed=seed).task)
        assert sorted(counts.values()) == [2, 2, 3]
        extra[max(counts, key=counts.get)] += 1
    assert len(extra) == 3 and min(extra.values()) >= 8  # every task gets the extra one sometimes


def test_selection_input_errors(dataset):
    pool = extract_initial_states(dataset)
    with pytest.raises(ValueError, match="num_demos must be a whole number >= 1"):
        random_selection(pool, -1)
    with pytest.raises(ValueError, match="smaller than the pool's 3 tasks"):
        random_selection(pool, 2)
    with pytest.raises(ValueError, match="smaller than the pool's 3 tasks"):
        select_demonstrations(pool, torch.rand(12), SelectionConfig(num_demos=2))
    empty = type(pool)(episode_index=np.zeros(0, dtype=np.int64), task=[], states=torch.zeros(0, 6), source="table")
    with pytest.raises(ValueError, match="no demonstrations"):
        random_selection(empty, 1)
    with pytest.raises(ValueError, match="no demonstrations"):
        select_demonstrations(empty, torch.zeros(0), SelectionConfig(num_demos=1))


@pytest.mark.slow
def test_manifest_hash_refuses_another_pool(tmp_path):
    import subprocess
    import sys

    from lerobot_ext.selection import episode_list_hash

    source = build_dataset(tmp_path / "src", episodes=6, repo_id="local/hash_src", image=False)
    other = build_dataset(tmp_path / "other", episodes=9, repo_id="local/hash_other", image=False)
    sel = select_demonstrations(extract_initial_states(source), torch.rand(6, dtype=torch.float64),
                                SelectionConfig(num_demos=6, seed=0), dataset=source)
    assert sel.source["episodes_sha256"] == episode_list_hash(source.meta) != episode_list_hash(other.meta)
    sel.check_dataset(source.meta, curated=False)  # its own dataset passes
    with pytest.raises(ValueError, match="local/hash_src"):
        sel.check_dataset(other.meta, curated=False, name="local/hash_other")
    curated = write_curated_dataset(source, sel, tmp_path / "cur", repo_id="local/hash_cur")
    loaded = Selection.load(tmp_path / "cur" / "meta" / "crit_manifest.json")
    assert loaded.curated_episodes_sha256 == episode_list_hash(curated.meta)
    loaded.check_dataset(curated.meta, curated=True)
    with pytest.raises(ValueError, match="curated dataset written from 'local/hash_src'"):
        loaded.check_dataset(other.meta, curated=True)
    # lerobot-crit-train with the manifest on another dataset stops before training, exit 2, nothing written
    manifest = tmp_path / "cur" / "meta" / "crit_manifest.json"
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "lerobot_ext.train", f"--crit.manifest={manifest}",
                             "--dataset.repo_id=local/hash_other", f"--dataset.root={tmp_path / 'other'}",
                             "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
                             "--steps=1", f"--output_dir={out}"],
                            capture_output=True, text=True, timeout=300,
                            env={**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"})
    assert result.returncode == 2, result.stderr[-2000:]
    assert "local/hash_src" in result.stderr and "local/hash_other" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()
