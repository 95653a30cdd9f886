"""ManiSkill3 domain on the real simulator (CPU backend, state obs), and the exact wrapper algorithm."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from torchrl_crit import CriticalPerturbation, PerturbationSpace, ProposalConfig, keys

pytestmark = pytest.mark.maniskill  # ordered last by conftest.py (SAPIEN breaks later forks)


def _reference_wrapper_weights(scores: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """The paper's ManiSkill wrapper, written out independently: log w of each drawn candidate.

    Per step: if the guard has not tripped and max(c) > 0.5, ``q = 0.99 softmax(3 c) + 0.01/1331``,
    else uniform; ``w = (1/1331) / q``; the guard trips once the running product of weights
    drops below 1e-2 and keeps the rest of the episode uniform.
    """
    num = scores.shape[-1]
    log_w, running, tripped = [], 1.0, False
    for c, i in zip(scores, drawn, strict=True):
        if not tripped and c.max() > 0.5:
            soft = np.exp(3.0 * c - (3.0 * c).max())
            q = 0.99 * soft / soft.sum() + 0.01 / num
        else:
            q = np.full(num, 1.0 / num)
        w = (1.0 / num) / q[i]
        running *= w
        tripped = tripped or running < 1e-2
        log_w.append(math.log(w))
    return np.array(log_w)


class RecordedCriticality(nn.Module):
    """A 'network' on ``[t, force]`` that returns recorded criticality vectors ``c[t, k]``."""

    def __init__(self, recorded: torch.Tensor, space: PerturbationSpace) -> None:
        super().__init__()
        self.recorded, self.space, self.in_features = recorded, space, 1 + space.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = x[:, 0].round().long()
        index = ((x[:, 1:] + 1.0) / 2.0 * 10.0).round().long()  # grid coordinates on the 11^3 grid
        k = (index[:, 0] * 11 + index[:, 1]) * 11 + index[:, 2]
        return torch.logit(self.recorded[t, k].double().clamp(1e-6, 1 - 1e-6)).float()


def test_transform_maniskill_mode_is_the_papers_wrapper_on_recorded_criticality():
    space = PerturbationSpace.grid(11, dims=3)
    gen = torch.Generator().manual_seed(0)
    steps = 60
    # recorded criticality vectors: some steps below the gate (max <= 0.5), most above, sharp peaks
    recorded = torch.rand(steps, 1331, generator=gen) * 0.4
    hot = torch.rand(steps, generator=gen) > 0.3
    peaks = torch.randint(0, 1331, (steps, 40), generator=gen)
    for t in range(steps):
        if hot[t]:
            recorded[t, peaks[t]] = 0.6 + 0.4 * torch.rand(40, generator=gen)
    transform = CriticalPerturbation(space, RecordedCriticality(recorded, space),
                                     proposal=ProposalConfig.maniskill(), seed=3)
    from tensordict import TensorDict

    log_w, drawn, log_W = [], [], torch.zeros(1, dtype=torch.float64)
    for t in range(steps):
        out = transform.draw(TensorDict({"observation": torch.full((1, 1), float(t))}, [1]), log_W)
        drawn.append(int(out[keys.PERTURBATION_INDEX]))
        log_w.append(float(out[keys.LOG_STEP_WEIGHT]))
        log_W = out[keys.EPISODE_LOG_WEIGHT]
        np.testing.assert_allclose(float(out[keys.MAX_CRITICALITY]), float(recorded[t].max()), rtol=1e-5)
    reference = _reference_wrapper_weights(recorded.double().numpy(), np.array(drawn))
    np.testing.assert_allclose(np.array(log_w), reference, rtol=1e-6, atol=1e-9)
    # the draws exercised every branch: gated (w != 1), below the gate (w = 1), and the guard
    assert np.any(np.abs(reference) > 1e-6) and np.any(reference == 0.0)
    assert np.exp(np.cumsum(reference)).min() < 1e-2
    # after the guard trips every weight is 1
    tripped_at = int(np.argmax(np.exp(np.cumsum(reference)) < 1e-2))
    assert np.all(reference[tripped_at + 1:] == 0.0)
    # eps = 1 (evaluation mode) gives w = 1 everywhere
    transform.mode = "uniform"
    out = transform.draw(TensorDict({"observation": torch.zeros(1, 1)}, [1]))
    assert float(out[keys.LOG_STEP_WEIGHT]) == 0.0


def test_softmax_temperature_and_mixture_match_by_frequency():
    """Chi-square: draws under the gated softmax(3 c) mixture follow the reference q."""
    from scipy.stats import chisquare

    space = PerturbationSpace.grid(11, dims=3)
    c = torch.linspace(0.0, 1.0, 1331)  # max 1 > 0.5: gated
    recorded = c.expand(1, 1331)
    transform = CriticalPerturbation(space, RecordedCriticality(recorded, space),
                                     proposal=ProposalConfig.maniskill(), seed=5)
    from tensordict import TensorDict

    n = 40_000
    out = transform.draw(TensorDict({"observation": torch.zeros(n, 1)}, [n]))
    soft = torch.softmax(3.0 * c.double(), 0)
    q = 0.99 * soft + 0.01 / 1331
    # pool candidates into 11 bins of 121 so that every expected count is large
    observed = torch.bincount(out[keys.PERTURBATION_INDEX] // 121, minlength=11).double()
    expected = n * q.reshape(11, 121).sum(-1)
    assert chisquare(observed.numpy(), expected.numpy()).pvalue > 1e-3


# -- the real simulator ------------------------------------------------------------------
def _maniskill():
    pytest.importorskip("mani_skill")
    try:
        import sapien

        sapien.physx.PhysxCpuSystem()
        from torchrl_crit.domains.maniskill import ManiSkillDomain

        ManiSkillDomain().make_gym_env().close()
    except RuntimeError as err:  # no Vulkan device: run scripts/install_vulkan.sh
        pytest.skip(f"ManiSkill needs a Vulkan device (scripts/install_vulkan.sh): {err}")


@pytest.fixture(scope="module")
def domain():
    _maniskill()
    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

    return ManiSkillDomain(ManiSkillConfig(force_scale=0.2))


def _push(domain, direction, magnitude, steps=5, task="StackCube-v1"):
    from torchrl_crit.domains.maniskill import OBJECTS, ManiSkillForce

    env = domain.make_gym_env(task)
    env.reset(seed=0)
    body = getattr(env.maniskill_env, OBJECTS[task])
    start = body.pose.p[0].clone()
    force = ManiSkillForce("object", scale=magnitude)

    class Holder:
        _env = env

    for _ in range(steps):
        force.apply(Holder, None, torch.tensor(direction, dtype=torch.float32))
        env.step(np.zeros(8, dtype=np.float32))
    moved = (body.pose.p[0] - start).numpy()
    env.close()
    return moved


def test_force_moves_the_cube_in_the_commanded_direction_growing_with_magnitude(domain):
    assert np.abs(_push(domain, [1.0, 0.0, 0.0], 0.0)).max() < 1e-3  # no force: the cube rests
    along_x = [_push(domain, [1.0, 0.0, 0.0], m)[0] for m in (0.25, 0.5, 1.0)]  # above static friction
    assert 0 < along_x[0] < along_x[1] < along_x[2]
    back = _push(domain, [-1.0, 0.0, 0.0], 0.5)
    side = _push(domain, [0.0, 1.0, 0.0], 0.5)
    assert back[0] < -1e-3 and abs(back[1]) < abs(back[0]) / 5
    assert side[1] > 1e-3 and abs(side[0]) < side[1] / 5


def test_force_acts_on_the_peg_too(domain):
    moved = _push(domain, [0.0, 1.0, 0.0], 4.0, task="PegInsertionSide-v1")  # the peg weighs 0.27 kg
    assert moved[1] > 1e-3


@pytest.mark.parametrize("task", ["StackCube-v1", "PegInsertionSide-v1"])
def test_both_tasks_reset_step_and_fail_at_the_horizon_through_torchrl(domain, task):
    from torchrl.envs.utils import check_env_specs

    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

    short = ManiSkillDomain(ManiSkillConfig(task=task, horizon=8, force_scale=0.2))
    env = short.make_env(short.make_criticality_model().eval(), mode="guided", seed=0)
    check_env_specs(env)
    td = env.rollout(20, lambda td: td.set("action", torch.zeros(8)))
    assert td.shape == (8,) and td["observation"].shape == (8, 50)
    assert td["next", "terminated"][-1].item() and not td["next", "terminated"][:-1].any()  # failure at the horizon
    one_hot = td["observation"][0, 48:]
    assert one_hot.tolist() == ([1.0, 0.0] if task == "StackCube-v1" else [0.0, 1.0])
    assert short.criticality_inputs(td).shape == (8, 51)
    assert short.failed(td)


def test_episodes_are_a_function_of_the_env_seed_not_of_torchs_global_rng(domain):
    """Two envs seeded alike start every episode alike, whatever torch's global RNG did in between."""
    starts = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)  # ManiSkill's seedless reset used to draw the cubes from here
        env = domain.make_base_env(seed=3)
        first = env.reset()["observation"].clone()
        torch.rand(10)
        second = env.reset()["observation"].clone()
        env.close()
        starts.append((first, second))
    assert torch.equal(starts[0][0], starts[1][0]) and torch.equal(starts[0][1], starts[1][1])
    assert not torch.equal(starts[0][0], starts[0][1])  # successive episodes still differ


def test_stackcube_success_is_reported_as_a_successful_end(domain):
    from mani_skill.utils.structs.pose import Pose

    env = domain.make_base_env(seed=0)
    td = env.reset()
    base = env.base_env._env.maniskill_env
    top = base.cubeB.pose.p.clone()
    top[..., 2] += 0.04  # cube A resting on cube B (both 4 cm cubes)
    base.cubeA.set_pose(Pose.create_from_pq(p=top, q=base.cubeB.pose.q))
    outcome = []
    for _ in range(10):
        td = env.step(td.set("action", torch.zeros(8)))
        outcome.append((bool(td["next", "terminated"]), bool(td["next", "truncated"])))
        if any(outcome[-1]):
            break
        td = td["next"]
    assert outcome[-1] == (False, True)  # success: the episode ends without a failure


def test_horizon_per_task_falls_back_to_the_registered_one():
    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

    pytest.importorskip("mani_skill")
    domain = ManiSkillDomain(ManiSkillConfig(horizon={"PegInsertionSide-v1": 150}))
    assert domain.horizon("PegInsertionSide-v1") == 150 and domain.horizon("StackCube-v1") == 50
    with pytest.raises(ValueError, match="not among tasks"):
        ManiSkillConfig(horizon={"PickCube-v1": 10})


@pytest.mark.parametrize(("task", "horizon", "min_successes"), [("StackCube-v1", 80, 5), ("PegInsertionSide-v1", 150, 5)])
def test_scripted_expert_labels_solve_the_task_through_torchrl(domain, task, horizon, min_successes):
    """The expert's joint-delta labels, executed in the TorchRL env, solve the task (5 fixed seeds)."""
    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain
    from torchrl_crit.domains.maniskill.experts import JointDeltaLabeler

    no_force = ManiSkillDomain(ManiSkillConfig(task=task, horizon=horizon, force_scale=0.0))
    labeler = JointDeltaLabeler(task)
    successes = 0
    for seed in range(5):
        env = no_force.make_base_env(seed=seed)
        base = env.base_env._env.maniskill_env
        td = env.reset()
        for _ in range(horizon):
            label = labeler(base)
            assert label.shape == (8,) and np.abs(label).max() <= 1.0
            td = env.step(td.set("action", torch.as_tensor(label)))
            if td["next", "done"].item():
                successes += int(not td["next", "terminated"].item())
                break
            td = td["next"]
        env.close()
    labeler.close()
    assert successes >= min_successes


def test_expert_rotation_actions_turn_the_tcp_towards_the_target(domain):
    """The measured sign of ``pd_ee_delta_pose`` rotations: the experts' actions reduce the angle error."""
    import gymnasium as gym
    from scipy.spatial.transform import Rotation

    from torchrl_crit.domains.maniskill.experts import _ee_action, _rotation_vector

    env = gym.make("PegInsertionSide-v1", obs_mode="state", control_mode="pd_ee_delta_pose", sim_backend="cpu")
    env.reset(seed=0)
    tcp = env.unwrapped.agent.tcp
    for axis in np.eye(3):
        start = tcp.pose.sp.q
        target = (Rotation.from_rotvec(0.2 * axis) * Rotation.from_quat(start, scalar_first=True)).as_quat(scalar_first=True)
        errors = []
        for _ in range(4):
            errors.append(float(np.linalg.norm(_rotation_vector(tcp.pose.sp.q, target))))
            action = _ee_action(np.zeros(3), _rotation_vector(tcp.pose.sp.q, target), 1.0, max_step=0.03, max_rotation=0.06)
            env.step(action)
        assert errors[-1] < errors[0] - 0.03, (axis, errors)
    env.close()


def test_batched_env_specs_resets_and_the_recipes_observation_layout(domain):
    """ManiSkillBatchedEnv: TorchRL's spec check, truncation at the horizon with the done sub-envs reset,
    the task one-hot per slice, the recipe wrapper's padded layout, and clear errors."""
    from torchrl.envs.utils import check_env_specs

    from torchrl_crit.domains.maniskill import pad_observation
    from torchrl_crit.domains.maniskill.batched import ManiSkillBatchedEnv

    tasks = ["StackCube-v1", "PegInsertionSide-v1"]
    env = ManiSkillBatchedEnv(tasks, 1, one_hot_tasks=tasks, horizon={"StackCube-v1": 3, "PegInsertionSide-v1": 4},
                              sim_backend="cpu")
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(9, break_when_any_done=False)
    truncated = td["next", "truncated"].squeeze(-1)
    assert truncated[0].nonzero().reshape(-1).tolist() == [2, 5, 8]  # StackCube every 3 steps
    assert truncated[1].nonzero().reshape(-1).tolist() == [3, 7]  # PegInsertionSide every 4
    assert not torch.equal(td["observation"][0, 3], td["next", "observation"][0, 2])  # a reset started anew
    one_hot = td["observation"][..., 48:]
    assert (one_hot[0] == torch.tensor([1.0, 0.0])).all() and (one_hot[1] == torch.tensor([0.0, 1.0])).all()
    env.close()

    state = torch.arange(43, dtype=torch.float32)
    recipe_env = domain.make_gym_env("PegInsertionSide-v1")  # the recipe's ManiSkillTask wrapper
    assert torch.equal(pad_observation(state, 1, 2), torch.as_tensor(recipe_env._obs(state.numpy())["observation"]))
    recipe_env.close()
    with pytest.raises(ValueError, match="does not fit"):
        pad_observation(torch.zeros(49), 0, 2)
    with pytest.raises(ValueError, match="one env per process"):
        ManiSkillBatchedEnv(["StackCube-v1"], 2, sim_backend="cpu")
    with pytest.raises(ValueError, match="not among one_hot_tasks"):
        ManiSkillBatchedEnv(["StackCube-v1"], 1, one_hot_tasks=["PegInsertionSide-v1"], sim_backend="cpu")


def test_insertion_standoff_presses_within_the_capture_band_and_backs_off_continuously():
    """The peg expert's standoff: pressed 3 mm into the entrance within 4 mm of the axis (the hole's
    clearance is 3 mm), then rising smoothly and monotonically with the lateral error; push through once in."""
    from torchrl_crit.domains.maniskill.experts import insertion_standoff

    half_length = 0.1
    outside = -half_length - 0.01
    lateral = np.linspace(0.0, 0.05, 501)
    standoff = np.array([insertion_standoff(outside, e, half_length) for e in lateral])
    assert np.allclose(standoff[lateral <= 0.004], half_length - 0.003)
    assert np.all(np.diff(standoff) >= 0) and np.abs(np.diff(standoff)).max() < 1e-3  # no switch to chatter at
    assert standoff[-1] == pytest.approx(half_length - 0.003 + 0.07)
    assert insertion_standoff(-half_length + 0.003, 0.03, half_length) == -0.01  # head in: push through


def test_task_heads_answer_each_row_with_its_tasks_head_and_train_only_that_head():
    """TaskHeads: row i is head k(i)'s output, k the argmax of the trailing one-hot, for any batch shape;
    a loss on one task's rows moves that head only; fewer than 2 heads is an error."""
    from torchrl_crit.domains import TaskHeads

    torch.manual_seed(0)
    heads = TaskHeads([nn.Linear(5, 3), nn.Linear(5, 3), nn.Linear(5, 3)])
    x = torch.randn(4, 6, 5)
    task = torch.randint(0, 3, (4, 6))
    x[..., 2:] = nn.functional.one_hot(task, 3).float()
    out = heads(x)
    assert out.shape == (4, 6, 3)
    for k in range(3):
        assert torch.allclose(out[task == k], heads.heads[k](x[task == k]))
    assert torch.equal(heads.task_ids(x), task)
    heads(x[task == 1]).sum().backward()
    grads = [heads.heads[k].weight.grad for k in range(3)]
    assert grads[0] is None or not grads[0].any()
    assert grads[1].abs().sum() > 0 and (grads[2] is None or not grads[2].any())
    with pytest.raises(ValueError, match="at least 2"):
        TaskHeads([nn.Linear(5, 3)])


def test_shipped_task_heads_baseline_acts_as_its_sources_on_their_tasks():
    """baseline_heads.pt (train_baseline.py --compose): on StackCube rows it is baseline.pt, on
    PegInsertionSide rows baseline_both.pt (mean and scale of the action distribution, to float precision)."""
    from pathlib import Path

    from tensordict import TensorDict

    from torchrl_crit.domains.maniskill import PADDED_OBS_DIM, ManiSkillConfig, ManiSkillDomain

    recipe = Path(__file__).resolve().parents[1] / "recipes" / "maniskill"
    state = torch.load(recipe / "baseline_heads.pt", weights_only=True)
    assert state["config"]["task_heads"] and set(state["config"]["composed_from"]) == {"StackCube-v1",
                                                                                         "PegInsertionSide-v1"}
    heads = ManiSkillDomain(ManiSkillConfig(task_heads=True)).make_actor(tuple(state["config"]["hidden"]))
    heads.load_state_dict(state["actor"])
    torch.manual_seed(1)
    obs = torch.zeros(64, PADDED_OBS_DIM + 2)
    obs[:, :PADDED_OBS_DIM] = torch.randn(64, PADDED_OBS_DIM)
    task = torch.arange(64) % 2
    obs[:, PADDED_OBS_DIM:] = nn.functional.one_hot(task, 2).float()
    td = TensorDict({"observation": obs}, [64])
    ours = heads.get_dist(td)
    for k, source in enumerate(("baseline.pt", "baseline_both.pt")):
        actor = ManiSkillDomain().make_actor(tuple(state["config"]["hidden"]))
        actor.load_state_dict(torch.load(recipe / source, weights_only=True)["actor"])
        theirs = actor.get_dist(td)
        assert torch.allclose(ours.deterministic_sample[task == k], theirs.deterministic_sample[task == k], atol=1e-6)
        assert torch.allclose(ours.scale[task == k], theirs.scale[task == k], atol=1e-6)
    # a recipe whose env.task_heads does not match the checkpoint says what to set
    from omegaconf import OmegaConf

    from torchrl_crit.evolve.artifacts import Artifacts

    env = OmegaConf.create({"baseline": "baseline_heads.pt", "actor_hidden": [256, 256], "task_heads": False})
    artifacts = Artifacts(None, ManiSkillDomain(), env, recipe)  # the baseline needs no run directory
    with pytest.raises(ValueError, match="set env.task_heads=true"):
        artifacts.baseline()


def test_baseline_script_composes_task_heads_and_fits_each_heads_standardizer_on_its_task(tmp_path):
    """train_baseline.py --compose writes a task-heads checkpoint the heads actor loads (sources recorded with
    their sha256; a missing task is refused before anything is written); --task-heads fits each head's input
    standardizer on its own task's rows."""
    import importlib.util
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_crit.domains import TaskHeads
    from torchrl_crit.domains.base import InputStandardizer
    from torchrl_crit.domains.maniskill import PADDED_OBS_DIM, ManiSkillConfig, ManiSkillDomain

    root = Path(__file__).resolve().parents[1]
    script = root / "recipes" / "maniskill" / "train_baseline.py"
    out = tmp_path / "heads.pt"
    cmd = [sys.executable, str(script), "--compose", "StackCube-v1=recipes/maniskill/baseline.pt",
           "PegInsertionSide-v1=recipes/maniskill/baseline.pt", "--out", str(out)]
    result = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    state = torch.load(out, weights_only=True)
    assert state["config"]["task_heads"] and len(state["config"]["composed_from"]["StackCube-v1"]["sha256"]) == 64
    actor = ManiSkillDomain(ManiSkillConfig(task_heads=True)).make_actor(tuple(state["config"]["hidden"]))
    actor.load_state_dict(state["actor"])

    spec = importlib.util.spec_from_file_location("train_baseline", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with pytest.raises(SystemExit, match=r"missing \['PegInsertionSide-v1'\]"):  # before anything is written
        module.compose({"StackCube-v1": root / "recipes" / "maniskill" / "baseline.pt"})
    heads_actor = ManiSkillDomain(ManiSkillConfig(task_heads=True)).make_actor((8,))
    obs = np.zeros((30, PADDED_OBS_DIM + 2), dtype=np.float32)
    obs[:10, 0], obs[:10, PADDED_OBS_DIM] = 5.0, 1.0  # StackCube rows: feature 0 is 5
    obs[10:, 0], obs[10:, PADDED_OBS_DIM + 1] = -1.0 + np.arange(20) % 2, 1.0  # peg rows: -1 / 0
    module.fit_standardizers(heads_actor, obs)
    heads = next(m for m in heads_actor.modules() if isinstance(m, TaskHeads))
    locs = [next(m for m in h.modules() if isinstance(m, InputStandardizer)).loc[0].item() for h in heads.heads]
    assert locs == [5.0, -0.5]
