"""CriticalPerturbation / ApplyPerturbation: TorchRL's transform contract plus statistics."""

import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_crit import (
    ActionNoise,
    ApplyPerturbation,
    CandidateScorer,
    CriticalityMLP,
    CriticalPerturbation,
    MujocoBodyForce,
    PerturbationSpace,
    ProposalConfig,
    keys,
    mixture_proposal,
)

pytest.importorskip("mujoco")

OBS = 11  # Hopper-v5 observation size
SPACE = PerturbationSpace.grid(3, dims=3)  # 27 force directions


def _model(seed=0):
    torch.manual_seed(seed)
    return CriticalityMLP(OBS + 3, (16,)).eval()


def _inner(scale=30.0):
    return TransformedEnv(GymEnv("Hopper-v5"), ApplyPerturbation(MujocoBodyForce("torso", scale=scale), SPACE))


def _crit(model=None, **kwargs):
    return CriticalPerturbation(SPACE, model if model is not None else _model(), seed=0, **kwargs)


def _full(**kwargs):
    env = _inner()
    env.append_transform(_crit(**kwargs))
    return env


# -- TorchRL's transform contract -------------------------------------------------------------
def test_single_trans_env_check():
    check_env_specs(_full())


def test_serial_trans_env_check():
    check_env_specs(SerialEnv(2, _full))


@pytest.mark.slow
def test_parallel_trans_env_check():
    env = ParallelEnv(2, _full, mp_start_method="fork")
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_trans_serial_env_check():
    env = TransformedEnv(SerialEnv(2, _inner), _crit())
    check_env_specs(env)
    td = env.rollout(10, break_when_any_done=False)
    assert td["perturbation"].shape == (2, 10, 3)


@pytest.mark.slow
def test_trans_parallel_env_check():
    env = TransformedEnv(ParallelEnv(2, _inner, mp_start_method="fork"), _crit())
    try:
        check_env_specs(env)
        td = env.rollout(10, break_when_any_done=False)
        assert td["perturbation"].shape == (2, 10, 3)
    finally:
        env.close()


def test_transform_no_env():
    t = _crit()
    td = t(TensorDict({"observation": torch.randn(7, OBS)}, [7]))
    assert td[keys.PERTURBATION].shape == (7, 3) and td[keys.PERTURBATION_INDEX].dtype == torch.long
    assert (td[keys.MAX_CRITICALITY] >= td[keys.CRITICALITY]).all()
    torch.testing.assert_close(td[keys.EPISODE_LOG_WEIGHT], td[keys.LOG_STEP_WEIGHT])
    assert torch.equal(td[keys.PERTURBATION], SPACE.candidates[td[keys.PERTURBATION_INDEX]])


def test_transform_compose():
    t = Compose(_crit())
    td = t(TensorDict({"observation": torch.randn(3, OBS)}, [3]))
    assert keys.EPISODE_LOG_WEIGHT in td.keys()


def test_out_keys_overridable():
    names = {"perturbation": "p", "perturbation_index": "i", "criticality": "c", "max_criticality": "m",
             "log_step_weight": "lw", "episode_log_weight": "lW"}
    env = _inner()
    env.append_transform(_crit(out_keys=names))
    check_env_specs(env)
    assert set(names.values()) <= set(env.observation_spec.keys())
    td = env.rollout(5, break_when_any_done=False)
    torch.testing.assert_close(td["next", "lW"], td["lw"].cumsum(0) + td["next", "lw"])  # log W accumulates


def test_set_keys_renames_one_entry_and_keeps_the_others():
    transform = _crit()
    transform.set_keys(episode_log_weight=("crit", "log_W"))
    env = _inner()
    env.append_transform(transform)
    check_env_specs(env)
    td = env.rollout(3)
    assert ("next", "crit", "log_W") in td.keys(True) and keys.LOG_STEP_WEIGHT in td.keys()
    assert keys.EPISODE_LOG_WEIGHT not in td.keys()


# -- TorchRL's transform contract for ApplyPerturbation alone (no CriticalPerturbation) ----------
class TestApplyPerturbationContract:
    """The 11 checks of TorchRL's ``TransformBase`` test class, for :class:`ApplyPerturbation`."""

    @staticmethod
    def _alone(applier=None):
        applier = applier if applier is not None else MujocoBodyForce("torso", scale=30.0)
        return TransformedEnv(GymEnv("Hopper-v5"), ApplyPerturbation(applier, SPACE))

    def test_single_trans_env_check(self):
        env = self._alone()
        check_env_specs(env)
        td = env.rollout(5)
        assert td["perturbation"].shape == (5, 3) and td["next", "perturbation"].shape == (5, 3)

    def test_serial_trans_env_check(self):
        check_env_specs(SerialEnv(2, self._alone))  # was keys_in_fake_not_in_real={'perturbation'}

    @pytest.mark.slow
    def test_parallel_trans_env_check(self):
        env = ParallelEnv(2, self._alone, mp_start_method="fork")
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_trans_serial_env_check(self):
        # an applier that acts on the step's input works over a batched env (a body force needs the sub-env)
        env = TransformedEnv(SerialEnv(2, lambda: GymEnv("Hopper-v5")), ApplyPerturbation(ActionNoise(0.1), SPACE))
        check_env_specs(env)

    @pytest.mark.slow
    def test_trans_parallel_env_check(self):
        env = TransformedEnv(ParallelEnv(2, lambda: GymEnv("Hopper-v5"), mp_start_method="fork"),
                             ApplyPerturbation(ActionNoise(0.1), SPACE))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_transform_no_env(self):
        transform = ApplyPerturbation(ActionNoise(0.5), SPACE)
        td = TensorDict({"action": torch.zeros(2, 3), "perturbation": torch.ones(2, 3)}, [2])
        assert transform(td.clone())["action"].abs().sum() == 0  # forward: nothing to write
        with pytest.raises(RuntimeError, match="TransformedEnv"):
            transform.inv(td)  # applying needs the simulator behind an env

    def test_transform_compose(self):
        env = TransformedEnv(GymEnv("Hopper-v5"), Compose(ApplyPerturbation(ActionNoise(0.5), SPACE)))
        check_env_specs(env)
        td = env.reset()
        td["action"], td["perturbation"] = torch.zeros(3), torch.tensor([1.0, -1.0, 0.0])
        torch.testing.assert_close(env.transform.inv(td)["action"], torch.tensor([0.5, -0.5, 0.0]))

    def test_transform_env(self):
        env = self._alone(MujocoBodyForce("torso", scale=200.0))
        assert env.full_state_spec["perturbation"] == env.observation_spec["perturbation"]
        env.set_seed(0)
        td = env.reset()
        assert torch.equal(td["perturbation"], torch.zeros(3))  # a zero perturbation at reset
        td["perturbation"] = torch.tensor([1.0, 0.0, 0.0])
        td["action"] = torch.zeros(3)
        out = env.step(td)
        assert torch.equal(out["next", "perturbation"], torch.tensor([1.0, 0.0, 0.0]))  # carried to next
        pushed = env.base_env._env.unwrapped.data.qvel[0]
        env.set_seed(0)
        td = env.reset()
        td["action"] = torch.zeros(3)
        env.step(td)
        assert pushed > env.base_env._env.unwrapped.data.qvel[0] + 0.01  # the force acted

    def test_transform_model(self):
        transform = ApplyPerturbation(ActionNoise(0.5), SPACE)
        model = torch.nn.Sequential(transform)
        td = TensorDict({"action": torch.zeros(3), "perturbation": torch.ones(3)}, [])
        assert torch.equal(model(td)["action"], torch.zeros(3))  # no outputs outside an env

    def test_transform_rb(self):
        from torchrl.data import LazyTensorStorage, ReplayBuffer

        rb = ReplayBuffer(storage=LazyTensorStorage(10), transform=ApplyPerturbation(ActionNoise(0.5), SPACE))
        data = TensorDict({"action": torch.zeros(4, 3), "perturbation": torch.ones(4, 3)}, [4])
        with pytest.raises(RuntimeError, match="TransformedEnv"):  # writing inverts: no simulator to apply it to
            rb.extend(data)
        assert len(rb) == 0  # nothing half-written

    def test_transform_inverse(self):
        env = TransformedEnv(GymEnv("Hopper-v5"), ApplyPerturbation(ActionNoise(0.5), SPACE))
        td = env.reset()
        td["action"] = torch.zeros(3)
        td["perturbation"] = torch.tensor([1.0, 1.0, -1.0])
        torch.testing.assert_close(env.transform.inv(td.clone())["action"], torch.tensor([0.5, 0.5, -0.5]))
        del td["perturbation"]
        torch.testing.assert_close(env.transform.inv(td)["action"], torch.zeros(3))  # none given: zero


# -- the rest of the contract for CriticalPerturbation --------------------------------------------
def test_transform_env():
    env = _full()
    td = env.rollout(20, break_when_any_done=False)
    for name in ("perturbation", "perturbation_index", "criticality", "max_criticality", "log_step_weight",
                 "episode_log_weight"):
        assert name in env.observation_spec.keys() and ("next", name) in td.keys(True)
        assert env.observation_spec[name].is_in(td["next", name][0])


def test_transform_model():
    model = torch.nn.Sequential(_crit())
    td = model(TensorDict({"observation": torch.randn(5, OBS)}, [5]))
    assert td[keys.PERTURBATION].shape == (5, 3) and td[keys.LOG_STEP_WEIGHT].dtype == torch.float64


def test_transform_rb():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = ReplayBuffer(storage=LazyTensorStorage(20), transform=_crit())
    rb.extend(TensorDict({"observation": torch.randn(10, OBS)}, [10]))
    sample = rb.sample(6)  # draws for the sampled states (e.g. relabelling stored states)
    assert sample[keys.PERTURBATION_INDEX].shape == (6,) and (sample[keys.PERTURBATION_INDEX] >= 0).all()


def test_transform_inverse():
    transform = _crit()
    td = TensorDict({"observation": torch.randn(3, OBS), "action": torch.zeros(3, 3)}, [3])
    out = transform.inv(td.clone())  # nothing to invert: the input passes unchanged
    assert set(out.keys()) == set(td.keys()) and torch.equal(out["action"], td["action"])


# -- behaviour ---------------------------------------------------------------------------------
def test_rollout_log_weights_are_exact_and_accumulate():
    model = _model()
    env = _full(model=model)
    td = env.rollout(200, break_when_any_done=False)
    scorer = CandidateScorer(model, SPACE.candidates)
    # re-score each state exactly as the transform did (one state per call)
    scores = torch.cat([scorer(td["observation"][t : t + 1].float()) for t in range(len(td))]).double()
    q = mixture_proposal(scores, epsilon=0.01)
    index = td[keys.PERTURBATION_INDEX]
    live = index >= 0
    expected = math.log(1 / 27) - q.gather(-1, index.clamp_min(0)[:, None]).squeeze(-1).log()
    torch.testing.assert_close(td[keys.LOG_STEP_WEIGHT][live], expected[live], rtol=1e-10, atol=1e-12)
    # the running log W restarts at every episode start and sums the step weights
    starts = torch.ones(len(td), dtype=torch.bool)
    starts[1:] = td["next", "done"][:-1].reshape(-1)
    running = torch.zeros((), dtype=torch.float64)
    for t in range(len(td)):
        running = td[keys.LOG_STEP_WEIGHT][t] if starts[t] else running + td[keys.LOG_STEP_WEIGHT][t]
        assert td[keys.EPISODE_LOG_WEIGHT][t].item() == pytest.approx(running.item(), abs=1e-9)
    # no draw is made for a terminal state: the episode's log W is final in "next"
    done = td["next", "done"].reshape(-1)
    assert done.any()
    assert (td["next", keys.PERTURBATION_INDEX][done] == -1).all()
    torch.testing.assert_close(td["next", keys.EPISODE_LOG_WEIGHT][done], td[keys.EPISODE_LOG_WEIGHT][done])


def test_one_deviation_rollout_keeps_a_schedule_per_episode_and_the_mixture_weight():
    steps = 4
    env = TransformedEnv(SerialEnv(2, _inner), _crit(proposal=ProposalConfig.one_deviation(steps, epsilon=0.2)))
    check_env_specs(env)
    td = env.rollout(80, break_when_any_done=False)  # Hopper falls within ~20 random steps: partial resets
    done = td["next", "done"].squeeze(-1)
    assert int(done.sum()) >= 4
    for row in range(2):
        episode = td[row]
        starts = torch.ones(len(episode), dtype=torch.bool)
        starts[1:] = done[row, :-1]
        inverse, previous = None, (None, None)
        for t in range(len(episode)):
            step, slot = int(episode[keys.DRAW_STEP][t]), int(episode[keys.DEVIATION_STEP][t])
            if starts[t]:
                assert step == 0 and 0 <= slot < steps
                inverse = 1.0
            else:  # the schedule goes on across the other env's resets
                assert (step, slot) == (previous[0] + 1, previous[1])
            ratio = math.exp(-float(episode[keys.LOG_STEP_WEIGHT][t]))  # W^{-1} += (r - 1) / H for t < H
            inverse += (ratio - 1.0) / steps if step < steps else 0.0
            assert float(episode[keys.EPISODE_LOG_WEIGHT][t]) == pytest.approx(-math.log(inverse), abs=1e-9)
            previous = (step, slot)
    # the weight is bounded: W <= H / (eps min(T, H))
    assert float(td["next", keys.EPISODE_LOG_WEIGHT][done].exp().max()) <= steps / 0.2 + 1e-9
    # and without a one-deviation proposal the schedule is there, without a slot
    td = _full().rollout(5)
    assert td[keys.DRAW_STEP].tolist() == [0, 1, 2, 3, 4] and bool((td[keys.DEVIATION_STEP] == -1).all())


def test_uniform_mode_weights_are_one_and_mode_switches_in_place():
    env = _full()
    td = env.rollout(30, break_when_any_done=False)
    assert td[keys.LOG_STEP_WEIGHT].abs().max() > 0
    env.transform[-1].mode = "uniform"
    td = env.rollout(30, break_when_any_done=False)
    assert td[keys.LOG_STEP_WEIGHT].abs().max() < 1e-12
    with pytest.raises(ValueError, match="mode"):
        env.transform[-1].mode = "random"


def test_uniform_mode_frequencies_match_natural_chi_square():
    natural = torch.softmax(torch.linspace(-1, 1, 27, dtype=torch.float64), 0)
    space = PerturbationSpace(SPACE.candidates, natural=natural)
    t = CriticalPerturbation(space, _model(), mode="uniform", seed=1)
    n = 60_000
    td = t(TensorDict({"observation": torch.randn(n, OBS)}, [n]))
    counts = torch.bincount(td[keys.PERTURBATION_INDEX], minlength=27).numpy()
    assert stats.chisquare(counts, natural.numpy() * n).pvalue > 0.001
    torch.testing.assert_close(td[keys.LOG_STEP_WEIGHT], torch.zeros(n, dtype=torch.float64))


@pytest.mark.parametrize("two_stage", [False, True])
def test_uniform_mode_scores_only_when_asked_and_draws_the_same_either_way(two_stage, monkeypatch):
    from torchrl_crit.core.two_stage import CellPartition

    calls = []
    for name in ("logits", "subset_logits"):  # every scoring path of CandidateScorer
        original = getattr(CandidateScorer, name)
        monkeypatch.setattr(CandidateScorer, name,
                            lambda self, *a, _f=original, _n=name, **k: calls.append(_n) or _f(self, *a, **k))

    space = PerturbationSpace.grid(4, dims=2)  # 16 candidates; two-stage: 4 cells of 4
    partition = CellPartition.from_grid(space, 2) if two_stage else None
    torch.manual_seed(0)
    model = CriticalityMLP(OBS + 2, (16,)).eval()
    obs = TensorDict({"observation": torch.randn(500, OBS)}, [500])
    plain = CriticalPerturbation(space, model, mode="uniform", seed=3, partition=partition)
    out = plain(obs.clone())
    assert calls == []  # nothing reads the scores: the model never runs
    assert out[keys.CRITICALITY].isnan().all() and out[keys.MAX_CRITICALITY].isnan().all()
    scored = CriticalPerturbation(space, model, mode="uniform", seed=3, partition=partition, score_uniform=True)
    got = scored(obs.clone())
    assert calls
    torch.testing.assert_close(got[keys.PERTURBATION_INDEX], out[keys.PERTURBATION_INDEX])  # same numbers
    torch.testing.assert_close(got[keys.LOG_STEP_WEIGHT], torch.zeros(500, dtype=torch.float64))
    with torch.no_grad():
        full = CandidateScorer(model, space.candidates)(obs["observation"])  # [500, 16]
    index = got[keys.PERTURBATION_INDEX]
    torch.testing.assert_close(got[keys.CRITICALITY], full.gather(1, index[:, None]).squeeze(1))
    if two_stage:  # as the two-stage draw reports it: max over the cell representatives and the drawn cell
        cell_max = full[torch.arange(500)[:, None], partition.members[partition.cell_of()[index]]].amax(1)
        with torch.no_grad():
            reps = CandidateScorer(model, partition.representatives_for(space.candidates))(obs["observation"])
        torch.testing.assert_close(got[keys.MAX_CRITICALITY], torch.maximum(reps.amax(1), cell_max))
    else:
        torch.testing.assert_close(got[keys.MAX_CRITICALITY], full.amax(1))


def test_routed_policy_refuses_unscored_max_criticality():
    from tensordict.nn import TensorDictModule

    from torchrl_crit import RoutedPolicy

    def const(value):
        return TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 1), float(value)),
                                in_keys=["observation"], out_keys=["action"])

    policy = RoutedPolicy(const(0), const(1), tau=0.5)
    td = TensorDict({"observation": torch.zeros(3, OBS), keys.MAX_CRITICALITY: torch.full((3,), float("nan"))}, [3])
    with pytest.raises(ValueError, match="score_uniform=True"):
        policy(td)


def test_guided_mode_frequencies_match_q_chi_square():
    model = _model(3)
    with torch.no_grad():
        model.first_linear.weight[:, :OBS] = 0.0  # criticality independent of the state: q is constant
    t = CriticalPerturbation(SPACE, model, proposal=ProposalConfig(epsilon=0.2), seed=2)
    n = 60_000
    td = t(TensorDict({"observation": torch.randn(n, OBS)}, [n]))
    q = mixture_proposal(CandidateScorer(model, SPACE.candidates)(torch.zeros(1, OBS)).double(), epsilon=0.2)[0]
    counts = torch.bincount(td[keys.PERTURBATION_INDEX], minlength=27).numpy()
    assert stats.chisquare(counts, q.numpy() * n).pvalue > 0.001
    expected = (torch.log(torch.tensor(1 / 27, dtype=torch.float64)) - q.log())[td[keys.PERTURBATION_INDEX]]
    torch.testing.assert_close(td[keys.LOG_STEP_WEIGHT], expected)


def test_guard_falls_back_to_natural_in_env():
    model = _model(4)
    with torch.no_grad():
        model.head.bias[1] += 8.0  # every candidate very critical: gate open, weights << 1
    t = CriticalPerturbation(SPACE, model, proposal=ProposalConfig.maniskill(), seed=0)
    td = TensorDict({"observation": torch.randn(4, OBS),
                     keys.EPISODE_LOG_WEIGHT: torch.full((4,), math.log(1e-3), dtype=torch.float64)}, [4])
    out = t(td)
    torch.testing.assert_close(out[keys.LOG_STEP_WEIGHT], torch.zeros(4, dtype=torch.float64))


def test_force_pushes_the_torso_in_the_commanded_direction():
    def forward_velocity(direction):
        env = _inner(scale=200.0)
        env.set_seed(0)
        td = env.reset()
        td["perturbation"] = torch.tensor([direction, 0.0, 0.0])
        xs = []
        for _ in range(5):
            td["action"] = torch.zeros(3)
            td = env.step(td)["next"].clone()
            td["perturbation"] = torch.tensor([direction, 0.0, 0.0])
            xs.append(env.base_env._env.unwrapped.data.qpos[0])
        return xs[-1]

    x_plus, x_zero, x_minus = forward_velocity(1.0), forward_velocity(0.0), forward_velocity(-1.0)
    assert x_plus > x_zero + 0.01 and x_minus < x_zero - 0.01


def test_action_noise_applier():
    space = PerturbationSpace.grid(3, dims=3)
    env = TransformedEnv(GymEnv("Hopper-v5"), ApplyPerturbation(ActionNoise(0.5), space))
    td = env.reset()
    td["action"] = torch.zeros(3)
    td["perturbation"] = torch.tensor([1.0, -1.0, 0.0])
    tin = env.transform.inv(td)
    torch.testing.assert_close(tin["action"], torch.tensor([0.5, -0.5, 0.0]))


def test_collector_and_multiprocess_collector():
    from torchrl.collectors import Collector, MultiSyncCollector

    collector = Collector(_full, policy=None, frames_per_batch=64, total_frames=128)
    for batch in collector:
        assert batch[keys.EPISODE_LOG_WEIGHT].dtype == torch.float64
        assert (batch[keys.PERTURBATION_INDEX] >= 0).all()
    collector.shutdown()
    multi = MultiSyncCollector([_full, _full], policy=None, frames_per_batch=64, total_frames=64)
    batches = list(multi)
    multi.shutdown()
    assert batches[0]["perturbation"].shape[-1] == 3 and batches[0].numel() == 64


def test_bad_construction():
    with pytest.raises(ValueError, match="candidates"):
        CriticalPerturbation(SPACE, CandidateScorer(_model(), torch.rand(5, 3)))
    with pytest.raises(ValueError, match="out_keys must map"):
        CriticalPerturbation(SPACE, _model(), out_keys=["a"])
    with pytest.raises(ValueError, match="unknown out key names"):
        CriticalPerturbation(SPACE, _model(), out_keys={"log_W": "x"})
    with pytest.raises(TypeError, match="applier"):
        ApplyPerturbation(object(), SPACE)
