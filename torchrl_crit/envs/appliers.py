"""How a chosen perturbation acts on an environment: a small protocol and built-in appliers.

:class:`~torchrl_crit.envs.transforms.ApplyPerturbation` calls ``applier.apply(env, tensordict,
perturbation)`` right before each physics step and ``applier.clear(env)`` at reset, so a new
domain plugs in by writing an applier, without touching the transforms.

Built in:

- :class:`MujocoBodyForce`: an external force (or torque) on a named MuJoCo body through
  ``data.xfrc_applied``, which MuJoCo keeps applying at every substep until it is changed, so it
  is held for the whole control step (all ``frame_skip`` substeps);
- :class:`ActionNoise`: additive noise ``a + scale * p`` on the action;
- :class:`TerrainBump`: a terrain bump realised by an env that edits its height field
  (:class:`~torchrl_crit.domains.go2.terrain.Go2TerrainEnv`).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase

__all__ = ["ActionNoise", "MujocoBodyForce", "PerturbationApplier", "TerrainBump", "unwrap_mujoco"]


@runtime_checkable
class PerturbationApplier(Protocol):
    """What :class:`~torchrl_crit.envs.transforms.ApplyPerturbation` needs from a domain."""

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        """Make ``perturbation`` act during the coming step; may edit and must return ``tensordict``."""

    def clear(self, env: Any) -> None:
        """Remove any lasting effect (called at reset)."""


def unwrap_mujoco(env: Any) -> Any:
    """The gymnasium ``MujocoEnv`` (with ``.model`` and ``.data``) behind a TorchRL env.

    Accepts a TorchRL ``GymEnv``/``GymWrapper`` (``env._env``), a gymnasium env with wrappers
    (``.unwrapped``), or the MuJoCo env itself.

    Raises:
        ValueError: if no object with MuJoCo ``model`` and ``data`` is found.
    """
    inner = getattr(env, "_env", env)
    inner = getattr(inner, "unwrapped", inner)
    if not (hasattr(inner, "model") and hasattr(inner, "data")):
        raise ValueError(
            f"{type(env).__name__} does not wrap a MuJoCo env (no .model/.data found); "
            "MujocoBodyForce needs a gymnasium MuJoCo env such as GymEnv('Hopper-v5')"
        )
    return inner


class MujocoBodyForce:
    r"""External force (or torque) ``scale * p`` on one MuJoCo body, in the world frame.

    .. math::

        \texttt{xfrc\_applied[body, 0:3]} = \text{scale} \cdot p \quad (\text{N})

    Args:
        body: name of the body the force acts on (e.g. ``"torso"``).
        scale: newtons per unit of ``p`` (scalar or one value per axis).
        torque: apply a torque (``xfrc_applied[body, 3:6]``, N m) instead of a force.

    Examples:
        >>> applier = MujocoBodyForce("torso", scale=50.0)
        >>> applier.scale.tolist()
        [50.0, 50.0, 50.0]
    """

    def __init__(self, body: str, *, scale: float | list[float] = 1.0, torque: bool = False) -> None:
        self.body = body
        self.scale = torch.as_tensor(scale, dtype=torch.float64).expand(3).clone()
        self.columns = slice(3, 6) if torque else slice(0, 3)
        self._body_ids: dict[int, int] = {}

    def _body_id(self, sim: Any) -> int:
        key = id(sim.model)
        if key not in self._body_ids:
            import mujoco

            body_id = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, self.body)
            if body_id < 0:
                names = [sim.model.body(i).name for i in range(sim.model.nbody)]
                raise ValueError(f"MuJoCo model has no body {self.body!r}; its bodies are {names}")
            self._body_ids[key] = body_id
        return self._body_ids[key]

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        """Set the body's force for the coming control step."""
        if perturbation.shape[-1] != 3 or perturbation.numel() != 3:
            raise ValueError(
                f"MujocoBodyForce takes one 3-D perturbation per (unbatched) env, got shape "
                f"{tuple(perturbation.shape)}: put ApplyPerturbation inside each sub-env"
            )
        sim = unwrap_mujoco(env)
        sim.data.xfrc_applied[self._body_id(sim), self.columns] = (
            self.scale * perturbation.reshape(3).to(torch.float64)
        ).numpy()
        return tensordict

    def clear(self, env: Any) -> None:
        """Zero the body's applied force/torque."""
        sim = unwrap_mujoco(env)
        sim.data.xfrc_applied[self._body_id(sim), self.columns] = 0.0


class ActionNoise:
    """Additive action noise ``a <- clip(a + scale * p)`` (``p`` has the action's shape).

    Args:
        scale: noise per unit of ``p`` (scalar or per action dim).
        action_key: the action entry to perturb.
        clip: clip to the action spec's bounds when it has them.
    """

    def __init__(self, scale: float | list[float] = 1.0, *, action_key: str = "action", clip: bool = True) -> None:
        self.scale = torch.as_tensor(scale, dtype=torch.float32)
        self.action_key = action_key
        self.clip = clip

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        """Add ``scale * p`` to the action in ``tensordict``."""
        action = tensordict.get(self.action_key)
        if perturbation.shape[-1] != action.shape[-1]:
            raise ValueError(
                f"ActionNoise: perturbation has {perturbation.shape[-1]} dims but the action "
                f"{self.action_key!r} has {action.shape[-1]}: use a space of the action's dimension"
            )
        noisy = action + self.scale.to(action.dtype) * perturbation.to(action.dtype)
        spec = getattr(env, "full_action_spec", None)
        spec = spec[self.action_key] if spec is not None and self.action_key in spec.keys(True) else None
        if self.clip and spec is not None and hasattr(spec, "space") and hasattr(spec.space, "low"):
            noisy = noisy.clamp(spec.space.low.to(noisy.dtype), spec.space.high.to(noisy.dtype))
        tensordict.set(self.action_key, noisy)
        return tensordict

    def clear(self, env: Any) -> None:
        """Nothing lasts beyond a step."""


class TerrainBump:
    """A terrain bump ``p = (forward, lateral, radius, height) in [-1, 1]^4`` for the coming step.

    The env behind the TorchRL wrapper must offer ``add_bump(p)`` and ``flatten_terrain()``
    (:class:`~torchrl_crit.domains.go2.terrain.Go2TerrainEnv` maps ``p`` to metres and edits its
    MuJoCo height field in place).
    """

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        """Realise the bump relative to the robot's current pose."""
        if perturbation.numel() != 4:
            raise ValueError(
                f"TerrainBump takes one 4-D perturbation per (unbatched) env, got shape {tuple(perturbation.shape)}"
            )
        unwrap_mujoco(env).add_bump(perturbation.reshape(4).double().numpy())
        return tensordict

    def clear(self, env: Any) -> None:
        """Flatten the terrain."""
        unwrap_mujoco(env).flatten_terrain()
