"""ManiSkill3 domain: StackCube / PegInsertionSide under a 3-D external force every step.

The env is ``gym.make(task, obs_mode="state", sim_backend=..., control_mode="pd_joint_delta_pos")``
behind ManiSkill's ``CPUGymWrapper`` and :class:`ManiSkillTask` (a gymnasium wrapper that hides
``env.unwrapped`` from TorchRL, which would read ``num_envs`` there, pads the observation to 48-D,
appends the task's one-hot for the multi-task policy and turns ManiSkill's success into the
project's outcome convention: success ends the episode by truncation, reaching the horizon
without success is a terminal failure, the paper's sparse failure signal at the horizon).

Perturbation: the 11^3 grid over ``[-1, 1]^3`` scaled to newtons by ``force_scale``, applied to
the manipulated object (``cubeA`` / ``peg``) or a robot link by :class:`ManiSkillForce`, which
re-applies it before *every* physics substep (a single ``apply_force`` lasts one substep).
The transform runs the paper's ManiSkill wrapper (:meth:`ProposalConfig.maniskill`: gate 0.5,
softmax with beta 3, eps 0.01, guard 1e-2). Criticality input: ``[48-D padded obs, force]`` =
51-D, the ``maniskill`` preset.

The multi-task policy is a single TanhNormal MLP on ``[padded obs, task one-hot]`` (50-D), the
documented simpler choice in place of the paper's mixture of experts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.domains.base import PerturbationDomain, TaskHeads, sub_env_seed

__all__ = ["OBJECTS", "ManiSkillConfig", "ManiSkillDomain", "ManiSkillForce", "ManiSkillTask", "pad_observation"]

#: The manipulated object of each task (the attribute of the ManiSkill env).
OBJECTS = {"StackCube-v1": "cubeA", "PegInsertionSide-v1": "peg"}
PADDED_OBS_DIM = 48


@dataclass
class ManiSkillConfig:
    """Settings of the ManiSkill domain.

    Args:
        tasks: the tasks of the multi-task policy (their order fixes the one-hot).
        rollout_tasks: the tasks batched envs cycle through (default: ``tasks``).
        task: the task of :meth:`ManiSkillDomain.make_base_env` (one of ``tasks``).
        force_scale: newtons per unit of the ``[-1, 1]^3`` grid, one value or one per task (the
            StackCube cube weighs 64 g, the peg 273 g).
        target: ``"object"`` (the task's manipulated object) or a robot link name.
        points_per_dim: grid points per axis (11 -> 1,331 forces).
        horizon: policy steps per episode, one value or one per task (None, or a task left out of
            the mapping: the task's registered ``max_episode_steps``).
        sim_backend: ``"cpu"`` here; ``"gpu"`` for many parallel envs on a CUDA machine.
        last_k: failed episodes label their last ``k`` steps positive.
        negative_keep: share of negative steps kept.
        task_heads: the actor has one network per task of ``tasks`` (:class:`~torchrl_crit.domains.base.TaskHeads`,
            selected by the one-hot) instead of one shared MLP (the paper's; a deviation: the shared network
            clones StackCube worse beside PegInsertionSide's long failing episodes).
    """

    tasks: tuple[str, ...] = ("StackCube-v1", "PegInsertionSide-v1")
    rollout_tasks: tuple[str, ...] | None = None
    task: str = "StackCube-v1"
    force_scale: float | dict[str, float] = 0.5
    target: str = "object"
    points_per_dim: int = 11
    horizon: int | dict[str, int] | None = None
    sim_backend: str = "cpu"
    last_k: int = 5
    negative_keep: float = 0.2
    task_heads: bool = False

    def __post_init__(self) -> None:
        self.tasks = tuple(self.tasks)
        self.rollout_tasks = tuple(self.rollout_tasks) if self.rollout_tasks is not None else self.tasks
        if not set(self.rollout_tasks) <= set(self.tasks):
            raise ValueError(f"rollout_tasks {self.rollout_tasks} must be among tasks {self.tasks}")
        unknown = [t for t in self.tasks if t not in OBJECTS] if self.target == "object" else []
        if unknown:
            raise ValueError(f"no manipulated object known for {unknown}; known: {sorted(OBJECTS)} "
                             "(or set target to a robot link name)")
        if self.task not in self.tasks:
            raise ValueError(f"task {self.task!r} is not one of tasks {self.tasks}")
        scales = self.force_scale.values() if isinstance(self.force_scale, dict) else [self.force_scale]
        if min(scales) < 0 or self.points_per_dim < 1:
            raise ValueError("force_scale must be >= 0 and points_per_dim >= 1")
        if isinstance(self.force_scale, dict) and not set(self.rollout_tasks) <= set(self.force_scale):
            raise ValueError(f"force_scale per task must name every task of {self.rollout_tasks}")
        if isinstance(self.horizon, dict) and not set(self.horizon) <= set(self.tasks):
            raise ValueError(f"horizon names tasks {sorted(set(self.horizon) - set(self.tasks))} "
                             f"that are not among tasks {self.tasks}")
        if self.sim_backend not in ("cpu", "gpu"):
            raise ValueError(f"sim_backend must be 'cpu' or 'gpu', got {self.sim_backend!r}")


def pad_observation(state: torch.Tensor, task_index: int, num_tasks: int) -> torch.Tensor:
    """``[..., D]`` ManiSkill state -> ``[..., 48 + num_tasks]``: zero-padded to 48-D, then the task one-hot.

    Examples:
        >>> pad_observation(torch.ones(2, 43), task_index=1, num_tasks=2)[0, 40:].tolist()
        [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    """
    if state.shape[-1] > PADDED_OBS_DIM:
        raise ValueError(f"a {state.shape[-1]}-D state does not fit the {PADDED_OBS_DIM}-D padded observation")
    out = state.new_zeros((*state.shape[:-1], PADDED_OBS_DIM + num_tasks))
    out[..., : state.shape[-1]] = state
    out[..., PADDED_OBS_DIM + task_index] = 1.0
    return out


class ManiSkillForce:
    """A constant external force on a ManiSkill actor or link during the whole coming step.

    ManiSkill's ``Actor.apply_force`` acts for one physics substep only, so the applier hooks the
    env's ``_before_simulation_step`` and re-applies the current force before every substep.

    Args:
        target: ``"object"`` (the task's manipulated object, :data:`OBJECTS`) or a robot link.
        scale: newtons per unit of the perturbation.
    """

    def __init__(self, target: str = "object", *, scale: float = 1.0) -> None:
        self.target, self.scale = target, float(scale)

    @staticmethod
    def _maniskill(env: Any) -> Any:
        inner = getattr(env, "_env", env)
        base = getattr(inner, "maniskill_env", None)
        if base is None:
            raise ValueError(f"{type(env).__name__} does not wrap a ManiSkill env (no ManiSkillTask inside)")
        return base

    def _body(self, base: Any) -> Any:
        if self.target == "object":
            name = OBJECTS.get(base.spec.id if base.spec is not None else "", None)
            if name is None:
                raise ValueError("target='object' needs a task listed in OBJECTS; name a robot link instead")
            return getattr(base, name)
        links = base.agent.robot.links_map
        if self.target not in links:
            raise ValueError(f"no robot link {self.target!r}; links: {sorted(links)}")
        return links[self.target]

    def _install(self, base: Any) -> None:
        if getattr(base, "_crit_force_hook", False):
            return
        original = base._before_simulation_step
        body = self._body(base)

        def before_substep() -> None:
            original()
            force = base._crit_force
            if force is not None:
                body.apply_force(force)

        base._before_simulation_step = before_substep
        base._crit_force = None
        base._crit_force_hook = True

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        """Hold ``scale * perturbation`` (N) on the target for every substep of the coming step."""
        if perturbation.numel() != 3:
            raise ValueError(f"ManiSkillForce takes one 3-D perturbation per env, got {tuple(perturbation.shape)}")
        base = self._maniskill(env)
        self._install(base)
        force = self.scale * perturbation.reshape(3).float()
        # the CPU backend's PhysX body takes a float32 numpy [3]; the GPU backend a tensor [N, 3]
        base._crit_force = force.to(base.device).reshape(1, 3) if base.gpu_sim_enabled else force.numpy()
        return tensordict

    def clear(self, env: Any) -> None:
        """No force until the next step's perturbation arrives."""
        base = self._maniskill(env)
        self._install(base)
        base._crit_force = None


def _task_wrapper_class():
    import gymnasium as gym

    class _ManiSkillTask(gym.Wrapper):
        def __init__(self, env: gym.Env, task_index: int, num_tasks: int, horizon: int) -> None:
            super().__init__(env)
            self.maniskill_env = env.unwrapped
            self.task_index, self.num_tasks, self.horizon = task_index, num_tasks, horizon
            self.observation_space = gym.spaces.Dict({
                "observation": gym.spaces.Box(-np.inf, np.inf, (PADDED_OBS_DIM + num_tasks,), np.float32),
                "crit_state": gym.spaces.Box(-np.inf, np.inf, (PADDED_OBS_DIM,), np.float32),
            })
            self._steps = 0

        @property
        def unwrapped(self):  # TorchRL reads num_envs from env.unwrapped: show it this wrapper
            return self

        def _obs(self, obs: np.ndarray) -> dict[str, np.ndarray]:
            state = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(-1))
            observation = pad_observation(state, self.task_index, self.num_tasks).numpy()
            return {"observation": observation, "crit_state": observation[:PADDED_OBS_DIM].copy()}

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            obs, info = self.env.reset(seed=seed, options=options)
            self._steps = 0
            return self._obs(obs), info

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._steps += 1
            success = bool(np.asarray(info.get("success", False)).any())
            at_horizon = self._steps >= self.horizon
            # success ends the episode (truncation); the horizon without success is a failure
            return self._obs(obs), float(reward), (at_horizon and not success), success, info

    return _ManiSkillTask


def ManiSkillTask(env: Any, task_index: int, num_tasks: int, horizon: int) -> Any:  # noqa: N802
    """Wrap a ``CPUGymWrapper`` ManiSkill env for TorchRL (see the module docstring)."""
    return _task_wrapper_class()(env, task_index, num_tasks, horizon)


class ManiSkillDomain(PerturbationDomain):
    """Env factories, failure rule, criticality input and labels of the ManiSkill domain.

    Args:
        config: the domain settings.

    Examples:
        >>> domain = ManiSkillDomain()
        >>> domain.space.num_candidates, domain.observation_dim, domain.criticality_input_dim
        (1331, 50, 51)
    """

    crit_state_keys = ("crit_state",)
    actor_scale_mapping = "biased_softplus_0.1"
    actor_init_gain = 0.01
    actor_input_standardizer = True  # state obs mixes metres, radians and velocities

    def __init__(self, config: ManiSkillConfig | None = None) -> None:
        self.config = config or ManiSkillConfig()
        self.task_heads = self.config.task_heads
        self.space = PerturbationSpace.grid(self.config.points_per_dim, dims=3)
        self.observation_dim = PADDED_OBS_DIM + len(self.config.tasks)
        self.action_low = -torch.ones(8)
        self.action_high = torch.ones(8)
        self.labeling = LastKLabeling(last_k=self.config.last_k, negative_keep=self.config.negative_keep,
                                      full_length=None)

    @property
    def criticality_input_dim(self) -> int:
        return PADDED_OBS_DIM + self.space.dim

    @property
    def num_tasks(self) -> int:
        return len(self.config.tasks)

    @property
    def task_names(self) -> tuple[str, ...]:
        return self.config.tasks

    def task_ids(self, observation: torch.Tensor) -> torch.Tensor:
        """The task of each observation: the argmax of its trailing one-hot."""
        return observation[..., -self.num_tasks:].argmax(-1)

    def actor_layers(self, hidden: tuple[int, ...] = (64, 64)) -> list[nn.Module]:
        """One MLP (behind its own input standardizer), or with ``config.task_heads`` one per task in
        :class:`~torchrl_crit.domains.base.TaskHeads`.
        """
        if not self.config.task_heads:
            return super().actor_layers(hidden)
        if self.num_tasks < 2:
            raise ValueError(f"task_heads needs at least 2 tasks in the one-hot, got {list(self.config.tasks)}: "
                             "set task_heads=false")
        return [TaskHeads([nn.Sequential(*super(ManiSkillDomain, self).actor_layers(hidden))
                           for _ in range(self.num_tasks)])]

    def make_criticality_model(self, hidden: tuple[int, ...] | None = None) -> nn.Module:
        """The ``maniskill`` preset (5-layer residual MLP, 512 wide, 51-D, 2-class); ``hidden``: ``[width]``."""
        from torchrl_crit.core.criticality.presets import make_criticality_model

        if hidden is not None and len(hidden) > 1:
            raise ValueError(f"criticality.hidden={list(hidden)}: the residual MLP has one width; give [width] (or null)")
        return make_criticality_model("maniskill", **({"width": int(hidden[0])} if hidden else {}))

    def horizon(self, task: str) -> int:
        """Policy steps per episode of ``task``."""
        horizon = self.config.horizon
        if isinstance(horizon, dict):
            horizon = horizon.get(task)
        if horizon is not None:
            return int(horizon)
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        return int(gym.spec(task).max_episode_steps)

    def make_gym_env(self, task: str | None = None) -> Any:
        """The wrapped gymnasium env of ``task`` (default: ``config.task``), no perturbation transform."""
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)
        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        task = task or self.config.task
        # enhanced_determinism: every reset draws its episode seed from the env's seeded main RNG;
        # without it a seedless reset initialises the objects from torch's global RNG, so the
        # episodes of env.set_seed(s) depended on whatever had drawn from torch before
        env = gym.make(task, obs_mode="state", sim_backend=self.config.sim_backend, num_envs=1,
                       control_mode="pd_joint_delta_pos", render_mode=None, enhanced_determinism=True)
        return ManiSkillTask(CPUGymWrapper(env), self.config.tasks.index(task), len(self.config.tasks),
                             self.horizon(task))

    def sub_env_factories(self, num_envs: int, seed: int) -> list[Any]:
        """One factory per sub-env, cycling through the rollout tasks from ``config.task`` on.

        One batched env serves the multi-task policy; a single env runs ``config.task``. Each
        sub-env has its own seed (:func:`~torchrl_crit.domains.base.sub_env_seed`).
        """
        import functools

        tasks = list(self.config.rollout_tasks)
        if self.config.task in tasks:  # start the cycle at config.task
            start = tasks.index(self.config.task)
            tasks = tasks[start:] + tasks[:start]
        return [functools.partial(self.make_base_env, sub_env_seed(seed, i), tasks[i % len(tasks)])
                for i in range(num_envs)]

    def make_base_env(self, seed: int = 0, task: str | None = None) -> Any:
        """One env: ``GymWrapper`` over :meth:`make_gym_env` plus the force applier."""
        from torchrl.envs import GymWrapper, TransformedEnv

        from torchrl_crit.envs.transforms import ApplyPerturbation

        task = task or self.config.task
        scale = self.config.force_scale
        applier = ManiSkillForce(self.config.target, scale=scale[task] if isinstance(scale, dict) else scale)
        env = TransformedEnv(GymWrapper(self.make_gym_env(task)), ApplyPerturbation(applier, self.space))
        env.set_seed(seed)
        return env
