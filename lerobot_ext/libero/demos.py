r"""LIBERO-format LeRobotDatasets recorded in the real simulator from chosen initial states.

LIBERO's demonstrations (and their LeRobot conversions) download from the hub, so the recipe
records its own with a scripted pick-and-place expert (libero_object's "pick up the X and place it
in the basket" tasks: above the object, down, close, lift 0.2 m, over the target, open). The
executed actions carry Gaussian noise (diverse states) while the recorded action is the expert's
noise-free action at the visited state (noise injection as in DART, which clones far better). The dataset has lerobot's LIBERO features (``action`` 7-D,
``observation.state`` 8-D = eef position + axis-angle + gripper, and with cameras
``observation.images.image`` / ``image2``) plus ``observation.environment_state`` (positions of the
two objects of interest) and ``observation.initial_state``: the episode's ``s0``, from which
:func:`~lerobot_ext.initial_state.extract_initial_states` recovers each demo's initial state.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ScriptedPickPlace", "record_demonstrations"]

#: OSC_POSE's position output range per step (robosuite default): action 1 = 5 cm.
OSC_POSITION_SCALE = 0.05


@dataclass
class ScriptedPickPlace:
    """Closed-loop pick-and-place on the positions of the object and the target.

    Args:
        grasp_height: grasp point above the object's frame (m).
        approach_height: hover height above the object before descending (m).
        lift: lift above the grasp height (m).
        close_steps: steps to close (and to open) the gripper.
        action_noise: std of Gaussian noise on the position part of the action.
        seed: seed of the noise.
    """

    grasp_height: float = 0.0
    approach_height: float = 0.10
    lift: float = 0.20
    close_steps: int = 12
    action_noise: float = 0.0
    seed: int = 0

    def reset(self, seed: int | None = None) -> None:
        self.phase, self.count, self.lift_to = 0, 0, 0.0
        self.rng = np.random.default_rng(self.seed if seed is None else seed)

    def __call__(self, eef: np.ndarray, environment_state: np.ndarray) -> np.ndarray:
        """The 7-D OSC action to execute for end-effector position ``eef`` and ``[object xyz, target xyz]``.

        The noise-free action of the same step is kept in :attr:`clean_action` (the label).
        """
        obj, target = environment_state[:3], environment_state[3:6]
        grip = -1.0
        if self.phase == 0:
            goal = obj + [0, 0, self.approach_height]
        elif self.phase == 1:  # start closing in the last 1.5 cm: the grasp decision depends on the state only
            goal = obj + [0, 0, self.grasp_height]
            grip = 1.0 if np.linalg.norm(goal - eef) < 0.015 else -1.0
        elif self.phase == 2:
            goal, grip = eef, 1.0
        elif self.phase == 3:
            goal, grip = np.array([eef[0], eef[1], self.lift_to]), 1.0
        elif self.phase == 4:
            goal, grip = np.array([target[0], target[1], self.lift_to]), 1.0
        else:
            goal = eef
        reached = np.linalg.norm(goal - eef) < (0.01 if self.phase == 1 else 0.02)
        if self.phase in (0, 1, 3, 4) and reached:
            self.phase += 1
            self.count = 0
        elif self.phase == 2:
            self.count += 1
            if self.count > self.close_steps:
                self.phase, self.lift_to = 3, float(eef[2] + self.lift)
        delta = np.clip((goal - eef) / OSC_POSITION_SCALE, -1, 1)
        self.clean_action = np.concatenate([delta, [0.0, 0.0, 0.0], [grip]]).astype(np.float32)
        noisy = self.clean_action.copy()
        noisy[:3] = np.clip(delta + self.rng.normal(0.0, self.action_noise, 3), -1, 1)
        return noisy


def _features(state_dim: int, cameras: bool, camera_size: int) -> dict[str, Any]:
    features = {
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (6,), "names": None},
        "observation.initial_state": {"dtype": "float32", "shape": (state_dim,), "names": None},
    }
    if cameras:
        for key in ("image", "image2"):
            features[f"observation.images.{key}"] = {"dtype": "image", "shape": (camera_size, camera_size, 3),
                                                     "names": ["height", "width", "channel"]}
    return features


def record_demonstrations(
    root: str | os.PathLike,
    repo_id: str,
    episodes: Sequence[tuple[str, int, np.ndarray, int]],
    *,
    expert: ScriptedPickPlace | None = None,
    pad_to: int | None = None,
    cameras: bool = False,
    camera_size: int = 128,
    successes_only: bool = True,
    max_steps: int = 300,
    progress: bool = True,
) -> tuple[Any, list[dict[str, Any]]]:
    """Record the expert from each ``(suite, task_id, initial_state, seed)`` into a LeRobotDataset.

    The dataset is written in ``root + ".tmp"`` and renamed to ``root`` when complete.

    Args:
        root: dataset folder (must not exist).
        repo_id: the dataset's repo id.
        episodes: ``(suite, task_id, state, seed)`` per attempted demonstration.
        expert: the scripted expert (default :class:`ScriptedPickPlace` with noise 0.3).
        pad_to: width of ``observation.initial_state`` (default: the largest state).
        cameras: record the two 128x128 camera images.
        camera_size: image size.
        successes_only: keep only successful attempts (as demonstration datasets do).
        max_steps: step limit of an attempt.
        progress: show a tqdm bar.

    Returns:
        ``(LeRobotDataset, attempts)``; ``attempts`` lists per attempt its suite, task, seed,
        success, steps and (when kept) its episode index.
    """
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.envs.utils import preprocess_observation
    from tqdm.auto import tqdm

    from lerobot_ext.libero.env import CritLiberoEnv

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; remove it or choose another dataset root")
    if not episodes:
        raise ValueError("no episodes to record")
    expert = expert or ScriptedPickPlace(action_noise=0.3)
    pad_to = pad_to or max(len(np.asarray(e[2])) for e in episodes)
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    dataset = LeRobotDataset.create(repo_id=repo_id, root=tmp, fps=20, use_videos=False,
                                    features=_features(pad_to, cameras, camera_size))
    envs: dict[tuple[str, int], CritLiberoEnv] = {}
    processors: dict[str, Any] = {}
    attempts = []
    try:
        for suite, task_id, state, seed in tqdm(episodes, desc="recording demonstrations", disable=not progress):
            key = (suite, int(task_id))
            if key not in envs:
                envs[key] = CritLiberoEnv(suite, int(task_id), initial_states=np.asarray(state)[None], cameras=cameras,
                                          camera_size=camera_size, pad_to=pad_to)
            env = envs[key]
            env.initial_states = np.asarray(state, dtype=np.float64)[None]
            env.state_index = 0
            if suite not in processors:
                processors[suite] = LiberoEnvConfig(task=suite).get_env_processors()[0]
            processor = processors[suite]
            obs, _ = env.reset(seed=int(seed))
            expert.reset(int(seed))
            frames, success, steps = [], False, 0
            for steps in range(1, max_steps + 1):  # noqa: B007 (steps is recorded below)
                batch = processor(preprocess_observation({k: _batched(v) for k, v in obs.items()}))
                action = expert(np.asarray(obs["robot_state"]["eef"]["pos"]), np.asarray(obs["environment_state"]))
                frame = {"action": expert.clean_action, "task": env.task_description,
                         "observation.state": batch["observation.state"][0].numpy().astype(np.float32),
                         "observation.environment_state": obs["environment_state"].astype(np.float32),
                         "observation.initial_state": obs["initial_state"].astype(np.float32)}
                if cameras:
                    for cam in ("image", "image2"):
                        image = batch[f"observation.images.{cam}"][0]
                        frame[f"observation.images.{cam}"] = (image.permute(1, 2, 0) * 255).to(torch.uint8).numpy()
                frames.append(frame)
                obs, _, terminated, _, info = env.step(action)
                if info["is_success"]:
                    success = True
                    break
                if terminated:
                    break
            attempt = dict(suite=suite, task_id=int(task_id), seed=int(seed), success=bool(success), steps=steps)
            if success or not successes_only:
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
                attempt["episode_index"] = dataset.meta.total_episodes - 1
            attempts.append(attempt)
    finally:
        for env in envs.values():
            env.close()
    if dataset.meta.total_episodes == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        raise RuntimeError(f"none of the {len(episodes)} attempts succeeded; nothing to write")
    dataset.finalize()
    os.replace(tmp, root)
    return LeRobotDataset(repo_id, root=root), attempts


def _batched(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _batched(v) for k, v in value.items()}
    return np.asarray(value)[None]
