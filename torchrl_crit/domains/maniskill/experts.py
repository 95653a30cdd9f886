r"""Scripted experts for the ManiSkill tasks and their labels in the policy's joint-delta actions.

ManiSkill's motion-planning solutions need mplib 0.1.1, whose planner segfaults on this stack
(Python 3.12, numpy 2), so the demonstrations come from closed-loop scripted experts: functions
of the current simulator state only (no phase memory, so that they can label any state a cloned
policy visits, DAgger-style). Each returns a ``pd_ee_delta_pose`` action (normalised position
delta, rotation delta, gripper); :class:`JointDeltaLabeler` turns it into the
``pd_joint_delta_pos`` action of the policy with the end-effector controller's own IK:

.. math::  d = (q_{\text{IK}}(T_{\text{ee}} \oplus \Delta) - q) / 0.1, \qquad a_{\text{joint}} = d / \max(1, \lVert d \rVert_\infty)

(the delta controller's range is +-0.1 rad per step, a larger step is scaled as a whole so
that the tcp keeps its direction; the experts move at most 3 cm and a few
hundredths of a radian per step so that the IK target stays within it; the gripper action is
shared by both control modes).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["EXPERTS", "JointDeltaLabeler", "insertion_standoff", "peg_insertion_expert", "stack_cube_expert"]

#: ``pd_ee_delta_pose`` / ``pd_ee_delta_pos`` scale of a unit position action (metres).
POSITION_SCALE = 0.1
#: ``pd_ee_delta_pose`` scale of a unit rotation action (radians).
ROTATION_SCALE = 0.1


def _smooth(x: float, width: float) -> float:
    """0 at ``x = 0``, 1 for ``x >= width``, smoothstep between: a continuous expert is easier to clone."""
    t = min(max(x / width, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def _rotation_vector(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Rotation vector of ``q_to * q_from^-1`` (world frame; quaternions w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    return (Rotation.from_quat(q_to, scalar_first=True) * Rotation.from_quat(q_from, scalar_first=True).inv()).as_rotvec()


def _ee_action(delta_position: np.ndarray, delta_rotation: np.ndarray | None, grip: float, *,
               max_step: float, max_rotation: float) -> np.ndarray:
    """Normalised ee action from world-frame deltas, each clipped by its norm."""
    norm = float(np.linalg.norm(delta_position))
    if norm > max_step:
        delta_position = delta_position * (max_step / norm)
    parts = [delta_position / POSITION_SCALE]
    if delta_rotation is not None:
        norm = float(np.linalg.norm(delta_rotation))
        if norm > max_rotation:
            delta_rotation = delta_rotation * (max_rotation / norm)
        # the controller turns the tcp by the inverse of its rotation action (measured on
        # ManiSkill 3.0.1: +0.05 about x, y or z turned the tcp by -0.05 about the same world axis)
        parts.append(-delta_rotation / ROTATION_SCALE)
    return np.concatenate([*parts, [grip]]).astype(np.float32)


#: The closing axis of the Panda's rest pose (world x).
REST_CLOSING_AXIS = np.array([1.0, 0.0])


def _top_down(closing_axis: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a top-down tcp (z axis down) whose fingers close along a horizontal 2-vector."""
    from scipy.spatial.transform import Rotation

    across = np.array([*closing_axis[:2], 0.0]) / max(float(np.linalg.norm(closing_axis[:2])), 1e-9)
    down = np.array([0.0, 0.0, -1.0])
    return Rotation.from_matrix(np.stack([np.cross(across, down), across, down], 1)).as_quat(scalar_first=True)


def _approach_closing_axis(cube_a: np.ndarray, cube_b: np.ndarray) -> np.ndarray:
    """The rest pose's closing axis (world x), or world y when cube B stands within 10 cm of A more along x than y.

    A function of where the cubes stand only. Clones of targets that depend on the wrist's own
    turn (the cube face nearest it) or on the cube's yaw (a 90-degree symmetry whose nearest
    face flips at 45 degrees) succeeded in 0% and 1% of 100 episodes (traced: hovering above the
    cube), so the fingers do not align with the faces; the expert still stacks 196 of 200
    episodes with cubes turned up to 45 degrees. Across x the open fingers reach 4 cm beyond A's
    centre: with B there they landed on it and the tcp could not descend.
    """
    to_b = cube_b[:2] - cube_a[:2]
    if float(np.linalg.norm(to_b)) < 0.1 and abs(float(to_b[0])) > abs(float(to_b[1])):
        return np.array([0.0, 1.0])
    return REST_CLOSING_AXIS


def stack_cube_expert(base: Any, *, max_rotation: float = 0.06) -> np.ndarray:
    """``pd_ee_delta_pose`` action (7) of the scripted StackCube expert, from the state of ``base`` alone.

    Go above cube A, descend, close, carry above cube B, descend, open: 196 of 200 episodes
    through :class:`JointDeltaLabeler` (env seed 1; the 4 it loses end stacked, not yet
    released). The tcp is held top-down (``pd_ee_delta_pose``): with position-only
    control its orientation drifted as the arm reached out (17 degrees of tilt at 0.73 m from the
    base), the tilted fingers pushed the cube away and the IK failed there, most of the 28% of
    episodes the position-only expert lost. The approach's yaw is :func:`_approach_closing_axis`;
    carrying keeps the grasp's. A is carried to where it rests on B (the target is A's position,
    not the tcp's: a grasp 2 mm high otherwise held A outside the 5-mm stacking band).
    Continuous in the state wherever it can be: the approach height over a cube falls smoothly
    with the horizontal distance and the turn still to make (no switch between "go above" and
    "descend"), so that a clone does not hover. Fingers closed on nothing open again and rise (as
    the peg expert).
    """
    tcp_pose, cube_a_pose = base.agent.tcp.pose.sp, base.cubeA.pose.sp
    tcp, cube_a, cube_b = tcp_pose.p, cube_a_pose.p, base.cubeB.pose.sp.p
    grasped = bool(base.agent.is_grasping(base.cubeA)[0])
    a_to_b = float(np.linalg.norm(cube_a[:2] - cube_b[:2]))
    on_b = a_to_b < 0.01 and abs(cube_a[2] - cube_b[2] - 0.04) < 0.006
    # top-down; carrying keeps the grasp's yaw, approaching takes the axis of where the cubes stand
    rotation = _top_down(tcp_pose.to_transformation_matrix()[:2, 1] if grasped else _approach_closing_axis(cube_a, cube_b))
    if on_b:  # release on top of cube B and back off upward
        target, grip = (tcp + [0, 0, 0.03]) if not grasped else tcp, 1.0
    elif grasped:  # carry A over B at a height that falls to the stacking height as A comes over B
        # the target is where the tcp must be for A (not the tcp) to sit 2 mm above its resting height
        # on B: with the tcp at B + 4.5 cm a grasp 2 mm high held A at 4.7 cm, outside the 5 mm band
        target = tcp + (cube_b + [0, 0, 0.042 + 0.05 * _smooth(a_to_b, 0.04)] - cube_a)
        grip = -1.0
    else:  # approach A: height falls with the horizontal distance and the angle; close once at the cube
        horizontal = float(np.linalg.norm(tcp[:2] - cube_a[:2]))
        angle = float(np.linalg.norm(_rotation_vector(tcp_pose.q, rotation)))
        missed = float(base.agent.robot.get_qpos()[0, -1]) < 0.005  # closed on nothing: open, rise, retry
        height = 1.0 if missed else max(_smooth(horizontal, 0.03), _smooth(angle, 0.6))
        target = cube_a + [0, 0, 0.08 * height]
        grip = -1.0 if horizontal < 0.01 and tcp[2] - cube_a[2] < 0.01 and angle < 0.3 and not missed else 1.0
    step = np.clip((target - tcp) * 1.5, -0.03, 0.03)
    norm = float(np.linalg.norm(step))
    if 1e-9 < norm < 0.01 and np.linalg.norm(target - tcp) > 0.003:
        step = step * (0.01 / norm)  # at least 1 cm per step until 3 mm away: no creeping a clone can stall in
    return _ee_action(step, _rotation_vector(tcp_pose.q, rotation), grip, max_step=np.inf, max_rotation=max_rotation)


def _top_down_grasp(peg_pose: Any, tcp_pose: Any, back: float) -> Any:
    """A top-down grasp ``back`` metres behind the peg's centre, fingers closing across it.

    The tcp's z axis points down, its y axis (the closing direction) is horizontal across the
    peg, with the sign nearer the current tcp's y (the smaller turn).
    """
    import sapien

    axis = peg_pose.to_transformation_matrix()[:3, 0].copy()
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    down = np.array([0.0, 0.0, -1.0])
    across = np.cross(down, axis)
    if across @ tcp_pose.to_transformation_matrix()[:3, 1] < 0:
        across = -across
    matrix = np.eye(4)
    matrix[:3, :3] = np.stack([np.cross(across, down), across, down], 1)
    matrix[:3, 3] = peg_pose.p - back * axis
    return sapien.Pose(matrix)


def insertion_standoff(head_depth: float, lateral: float, half_length: float, *, press: float = 0.003,
                       capture: float = 0.004) -> float:
    r"""How far back along the hole's axis the grasped peg is held from its inserted pose (metres).

    .. math::  \text{standoff} = \begin{cases} -1\,\text{cm} & d > -L + 2\,\text{mm} \\
               L - p + 2\,\text{cm}\; s\!\left(\tfrac{(e - c)^+}{6\,\text{mm}}\right)
               + 5\,\text{cm}\; s\!\left(\tfrac{(e - c)^+}{2\,\text{cm}}\right) & \text{else} \end{cases}

    with ``d`` the head's depth in the hole's frame (the entrance is at ``-L``), ``e`` the peg's
    lateral error to the axis, ``s`` a smoothstep, ``p = press`` and ``c = capture``. Within
    ``capture`` of the axis the head is pressed ``press`` into the entrance, so that the hole's
    3-mm clearance captures it (a head on the rim slides in as the lateral servo brings it over
    the hole); further off it backs off smoothly; once in, it is pushed 1 cm past the hole's
    centre. The expert before waited 2 cm before the entrance until ``e`` fell to ~1 mm
    (``(L + 2 cm) s(e / 3 mm)``), a precision its clones never reached (they stopped there with 3-7 mm).

    Examples:
        >>> round(insertion_standoff(-0.2, lateral=0.002, half_length=0.1), 4)  # near the axis: press in
        0.097
        >>> round(insertion_standoff(-0.2, lateral=0.05, half_length=0.1), 4)  # far off: wait 7 cm further back
        0.167
        >>> insertion_standoff(-0.05, lateral=0.002, half_length=0.1)  # head in the hole: push through
        -0.01
    """
    if head_depth > -half_length + 0.002:
        return -0.01
    over = max(lateral - capture, 0.0)
    return half_length - press + 0.02 * _smooth(over, 0.006) + 0.05 * _smooth(over, 0.02)


def peg_insertion_expert(base: Any, *, max_step: float = 0.03, max_rotation: float = 0.06,
                         gain: float = 3.0) -> np.ndarray:
    """``pd_ee_delta_pose`` action (7) of the scripted PegInsertionSide expert, from the state alone.

    Not grasped: a top-down grasp behind the peg's centre (as ManiSkill's motion-planning
    solution: ``max(5 cm, half length / 2 + 1 cm)`` towards the tail), approached from a height
    that falls with the distance across and along the peg and the angle, closed once within
    4 mm across (1.5 cm along, 0.1 rad); fingers closed on nothing open again and rise. Grasped:
    the tcp goes where it must be for the peg to sit at the goal pose shifted back along the hole's axis,
    ``T_tcp = goal * shift(-standoff) * (peg^-1 * tcp)`` with the peg-in-hand transform read live and
    the standoff of :func:`insertion_standoff` (the peg's lateral error ``e`` is the larger of its head's
    and its centre's distance to the axis, so that a tilt counts): pressed into the entrance within
    4 mm of the axis, pushed through once the head is in. ``gain`` amplifies the pose error: at
    gain 1 the arm sags ~2 mm under the peg, short of the 3 mm clearance.
    """
    import sapien

    tcp, peg = base.agent.tcp.pose.sp, base.peg.pose.sp
    half_length = float(base.peg_half_sizes[0, 0])
    if not bool(base.agent.is_grasping(base.peg, max_angle=20)[0]):
        back = max(0.05, half_length / 2 + 0.01)
        grasp = _top_down_grasp(peg, tcp, back=back)
        offset = tcp.p - grasp.p
        axes = grasp.to_transformation_matrix()[:3, :3]
        along, across = abs(float(offset @ axes[:, 0])), abs(float(offset @ axes[:, 1]))
        angle = float(np.linalg.norm(_rotation_vector(tcp.q, grasp.q)))
        # the height falls over a wide band (a clone cannot resolve mm-scale switches: with a 1 cm
        # band it hovered 5 cm above the peg); across the peg the fingers need ~4 mm, along it 1.5 cm
        misalignment = max(_smooth(across, 0.03), _smooth(along, 0.05), _smooth(angle, 0.3))
        missed = float(base.agent.robot.get_qpos()[0, -1]) < 0.005  # closed on nothing: open, rise, retry
        target_position = grasp.p + [0, 0, 0.08 * (1.0 if missed else misalignment)]
        target_rotation = grasp.q
        aligned = across < 0.004 and along < 0.015 and angle < 0.1 and offset[2] < 0.01
        grip = -1.0 if aligned and not missed else 1.0
    else:
        goal, hole = base.goal_pose.sp, base.box_hole_pose.sp
        head_in_hole = (hole.inv() * peg * sapien.Pose([half_length, 0, 0])).p
        centre_in_goal = (goal.inv() * peg).p
        lateral = max(float(np.linalg.norm(head_in_hole[1:])), float(np.linalg.norm(centre_in_goal[1:])))
        standoff = insertion_standoff(float(head_in_hole[0]), lateral, half_length)
        target = goal * sapien.Pose([-standoff, 0, 0]) * (peg.inv() * tcp)
        target_position, target_rotation, grip = target.p, target.q, -1.0
    return _ee_action(gain * (np.asarray(target_position) - tcp.p), _rotation_vector(tcp.q, target_rotation), grip,
                      max_step=max_step, max_rotation=max_rotation)


#: The scripted expert of each task and the control mode its action is in.
EXPERTS = {
    "StackCube-v1": (stack_cube_expert, "pd_ee_delta_pose"),
    "PegInsertionSide-v1": (peg_insertion_expert, "pd_ee_delta_pose"),
}


class JointDeltaLabeler:
    """The expert's ``pd_joint_delta_pos`` label at any state, through the IK of a twin env.

    The twin (same task, the expert's ee control mode) only lends its arm controller: its robot
    is set to the labelled env's joint positions and the controller computes the IK target of
    the expert's action (no physics step). The expert reads the labelled env's own state.

    Args:
        task: a task of :data:`EXPERTS`.
        ik_retries: how many times a step without IK solution is halved.

    Examples:
        >>> from torchrl_crit.domains.maniskill.experts import EXPERTS
        >>> EXPERTS["PegInsertionSide-v1"][1]  # the twin's control mode (JointDeltaLabeler(task)(env.unwrapped): [8])
        'pd_ee_delta_pose'
    """

    def __init__(self, task: str, *, ik_retries: int = 3) -> None:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        if task not in EXPERTS:
            raise ValueError(f"no scripted expert for {task}; experts exist for {sorted(EXPERTS)}")
        self.expert, mode = EXPERTS[task]
        self.twin = gym.make(task, obs_mode="state", control_mode=mode, sim_backend="cpu")
        self.twin.reset(seed=0)
        self.arm = self.twin.unwrapped.agent.controller.controllers["arm"]
        self.ik_retries = int(ik_retries)

    def __call__(self, base: Any) -> np.ndarray:
        """The 8-D label (7 joint deltas in [-1, 1], gripper) at the current state of ``base``.

        Where the IK finds no solution for the expert's step (the controller then holds the
        arm, a label of zero that a clone would stall on), the step is halved, up to
        ``ik_retries`` times. A joint step beyond the controller's 0.1 rad is scaled as a whole
        rather than clipped per joint: clipping turned the tcp off its path (at full reach a
        top-down approach tilted by 0.5 rad until the IK failed).
        """
        ee_action = self.expert(base)
        qpos = base.agent.robot.get_qpos()
        current = qpos[0, :7].cpu().numpy()
        self.twin.unwrapped.agent.robot.set_qpos(qpos)
        arm_action = ee_action[:-1]
        for _ in range(self.ik_retries + 1):
            self.arm.set_action(torch.as_tensor(arm_action[None]))
            joint_step = self.arm._target_qpos[0, :7].cpu().numpy() - current
            if np.abs(joint_step).max() > 1e-6 or np.abs(arm_action).max() < 1e-6:
                break
            arm_action = arm_action / 2  # no IK solution: the controller held the arm
        joint_delta = joint_step / 0.1
        joint_delta = joint_delta / max(1.0, float(np.abs(joint_delta).max()))  # a_joint = delta / max(1, |delta|_inf)
        return np.concatenate([joint_delta, ee_action[-1:]]).astype(np.float32)

    def close(self) -> None:
        """Close the twin env."""
        self.twin.close()
