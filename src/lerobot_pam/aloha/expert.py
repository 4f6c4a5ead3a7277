"""Scripted experts for gym_aloha: end-effector waypoints tracked by damped least-squares IK.

gym_aloha's joint-space envs (``AlohaTransferCube-v0``, ``AlohaInsertion-v0``) take a 14-dim
action, per arm (left first): 6 absolute joint-position targets (waist, shoulder, elbow,
forearm_roll, wrist_angle, wrist_rotate, radians) and a normalized gripper command (0 closed,
1 open; the env maps it linearly onto the finger position, ~0.02..0.06 m, clipped to the
actuator range). ``agent_pos`` reports the same 14 quantities measured.

The expert never touches the simulation it controls: at reset it copies the current state into
its own ``MjData`` (on the env's ``MjModel``, which it only reads). Every step it moves each
arm's *tool point* (the middle of the fingertip pads, :data:`TCP_OFFSET` ahead of
``gripper_link``) along a piecewise smooth pose trajectory, solving damped least-squares IK on that arm's 6 joints with MuJoCo's
Jacobian (``mj_jac`` at the tool point: position rows and rotation rows), warm-started from
the previous step's solution. The joint solution (plus the gripper command) is the action sent
through the standard env's ``step``. Object poses are read from the env's physics when a phase
starts (privileged information, as in ALOHA's scripted demos), so each phase aims at where the
object really is. No mocap bodies or weld constraints are used.

Phases (both arms move in each, 50 Hz steps), TransferCube: the right arm reaches above the
cube with a 60-degree pitched grasp, descends, closes, lifts the cube to the hand-over point;
the left arm, fingers opening vertically, approaches horizontally, closes on the cube's top and
bottom faces, the right arm opens and backs off. Insertion: each arm picks its object (right:
peg, left: socket) top-down, both lift and meet in the middle, the left holds the socket still
while the right pushes the peg into it along the socket's axis.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
SIDES = ("left", "right")
STATE_NAMES = [f"{side}_{joint}" for side in SIDES for joint in (*ARM_JOINTS, "gripper")]
TASKS = {"transfer_cube": "AlohaTransferCube-v0", "insertion": "AlohaInsertion-v0"}
TASK_PROMPTS = {
    "transfer_cube": "Pick up the red cube with the right arm and hand it over to the left arm.",
    "insertion": "Pick up the peg and the socket, one per arm, and insert the peg into the socket.",
}
TCP_OFFSET = 0.135  # m along gripper_link's x axis: the fingertip pads (tips end at ~0.154)
OPEN, CLOSED = 1.0, 0.0
ENV_FPS = 50


def smoothstep(s: np.ndarray | float) -> np.ndarray | float:
    """Minimum-jerk time scaling on [0, 1]: 0 velocity and acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def rotation(x_axis, y_axis) -> np.ndarray:
    """Rotation matrix whose columns are the (orthonormalized) x, y and x cross y axes."""
    x = np.asarray(x_axis, dtype=np.float64)
    x = x / np.linalg.norm(x)
    y = np.asarray(y_axis, dtype=np.float64)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def pitched_down(angle_deg: float, facing: float, fingers_along=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Gripper orientation: approach axis pointing horizontally along `facing` (+1 = +x, -1 = -x)
    and pitched `angle_deg` downward, fingers opening along world `fingers_along`."""
    angle = np.deg2rad(angle_deg)
    approach = np.array([facing * np.cos(angle), 0.0, -np.sin(angle)])
    return rotation(approach, fingers_along)


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking `current` onto `target` (both 3x3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(target @ current.T).as_rotvec()


def slerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Rotation matrix a * exp(s * log(a^T b))."""
    from scipy.spatial.transform import Rotation

    delta = Rotation.from_matrix(a.T @ b).as_rotvec()
    return a @ Rotation.from_rotvec(s * delta).as_matrix()


# ----------------------------------------------------------------------------- IK


class ArmIK:
    """Damped least-squares IK of one arm's tool point on a private copy of the model state."""

    def __init__(
        self,
        model,
        side: str,
        tcp_offset: float = TCP_OFFSET,
        damping: float = 0.05,
        rotation_weight: float = 0.3,
        posture_gain: float = 0.2,
    ):
        import mujoco

        self.mujoco = mujoco
        self.model = model
        self.data = mujoco.MjData(model)
        prefix = f"vx300s_{side}"
        self.body = model.body(f"{prefix}/gripper_link").id
        joints = [model.joint(f"{prefix}/{name}").id for name in ARM_JOINTS]
        self.qpos_adr = np.array([model.jnt_qposadr[j] for j in joints])
        self.dof_adr = np.array([model.jnt_dofadr[j] for j in joints])
        self.lower, self.upper = model.jnt_range[joints].T.copy()
        self.tcp_offset = np.array([tcp_offset, 0.0, 0.0])
        self.damping = damping
        self.rotation_weight = rotation_weight
        # Secondary task, in the null space of the pose task: keep forearm_roll near 0. With the
        # wrist straight, forearm_roll and wrist_rotate turn about one axis, and without this the
        # solver can slide onto the flipped wrist branch (roll -pi, wrist_angle negated, rotate +pi).
        self.posture_gain = posture_gain
        self.posture_weights = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def sync(self, qpos: np.ndarray) -> None:
        """Copy a full qpos (the env's state) into the private data."""
        self.data.qpos[:] = qpos

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool point position (3,) and gripper_link rotation (3, 3) for arm joints q (6,)."""
        self.data.qpos[self.qpos_adr] = q
        self.mujoco.mj_kinematics(self.model, self.data)
        rot = self.data.xmat[self.body].reshape(3, 3).copy()
        return self.data.xpos[self.body] + rot @ self.tcp_offset, rot

    def solve(
        self,
        q0: np.ndarray,
        position: np.ndarray,
        rot: np.ndarray | None,
        iterations: int = 20,
        tolerance: float = 1e-4,
    ) -> tuple[np.ndarray, float]:
        """Joint solution near q0 for the tool pose; returns (q, final position error in m)."""
        q = np.array(q0, dtype=np.float64)
        error_norm = np.inf
        for _ in range(iterations):
            current, current_rot = self.forward(q)
            position_error = position - current
            if rot is None:
                error = position_error
            else:
                error = np.r_[position_error, self.rotation_weight * rotation_error(rot, current_rot)]
            error_norm = float(np.linalg.norm(position_error))
            if np.linalg.norm(error) < tolerance:
                break
            self.mujoco.mj_comPos(self.model, self.data)
            self.mujoco.mj_jac(self.model, self.data, self._jacp, self._jacr, current, self.body)
            jac = self._jacp[:, self.dof_adr]
            if rot is not None:
                jac = np.vstack([jac, self.rotation_weight * self._jacr[:, self.dof_adr]])
            pinv = jac.T @ np.linalg.inv(jac @ jac.T + self.damping**2 * np.eye(len(jac)))
            null_space = np.eye(len(q)) - pinv @ jac
            step = pinv @ error - null_space @ (self.posture_gain * self.posture_weights * q)
            q = np.clip(q + step, self.lower, self.upper)
        return q, error_norm


# ----------------------------------------------------------------------------- plans


Target = Callable[["ScriptedExpert"], tuple[np.ndarray, np.ndarray]]


@dataclass
class Phase:
    """One segment: each arm's tool pose target (None = hold) and gripper command, over `steps`."""

    name: str
    steps: int
    left: Target | None = None
    right: Target | None = None
    left_gripper: float | None = None
    right_gripper: float | None = None


@dataclass
class _ArmState:
    q: np.ndarray  # planned joints (6,)
    position: np.ndarray  # planned tool position at the phase start
    rot: np.ndarray  # planned orientation at the phase start
    gripper: float
    goal: tuple[np.ndarray, np.ndarray] | None = None
    gripper_from: float = 0.0
    gripper_to: float = 0.0
    ik_error: float = 0.0


@dataclass
class ScriptedExpert:
    """Runs a phase list on a gym_aloha env: ``reset(env)`` once, then ``action = act()`` per step.

    Build one with :func:`make_expert`. ``done`` turns True after the last phase; ``act`` then
    keeps returning the last command.
    """

    task: str
    phases: list[Phase]
    env: object = None
    arms: dict[str, ArmIK] = field(default_factory=dict)
    state: dict[str, _ArmState] = field(default_factory=dict)
    phase_index: int = 0
    phase_step: int = 0
    max_ik_error: float = 0.0

    @property
    def physics(self):
        return self.env.unwrapped._env.physics

    @property
    def num_steps(self) -> int:
        return sum(phase.steps for phase in self.phases)

    @property
    def done(self) -> bool:
        return self.phase_index >= len(self.phases)

    def body_position(self, name: str) -> np.ndarray:
        return self.physics.named.data.xpos[name].copy()

    def body_rotation(self, name: str) -> np.ndarray:
        return self.physics.named.data.xmat[name].reshape(3, 3).copy()

    def geom_position(self, name: str) -> np.ndarray:
        return self.physics.named.data.geom_xpos[name].copy()

    def reset(self, env) -> None:
        """Bind to a freshly reset env: copy its model and state, start at the first phase."""
        self.env = env
        model = self.physics.model.ptr
        qpos = self.physics.data.qpos.copy()
        observed = self.physics.data.qpos
        self.arms, self.state = {}, {}
        for offset, side in ((0, "left"), (8, "right")):
            arm = ArmIK(model, side)
            arm.sync(qpos)
            q = qpos[arm.qpos_adr].copy()
            position, rot = arm.forward(q)
            gripper = float(_normalized_gripper(observed[offset + 6]))
            self.arms[side] = arm
            self.state[side] = _ArmState(q, position, rot, gripper, gripper_from=gripper, gripper_to=gripper)
        self.phase_index, self.phase_step, self.max_ik_error = 0, 0, 0.0
        self._start_phase()

    def _start_phase(self) -> None:
        if self.done:
            return
        phase = self.phases[self.phase_index]
        for side in SIDES:
            arm = self.state[side]
            arm.position, arm.rot = self.arms[side].forward(arm.q)
            target = getattr(phase, side)
            arm.goal = target(self) if target is not None else None
            arm.gripper_from = arm.gripper
            command = getattr(phase, f"{side}_gripper")
            arm.gripper_to = arm.gripper if command is None else command

    def act(self) -> np.ndarray:
        """The next 14-dim action (left arm, left gripper, right arm, right gripper)."""
        if not self.done:
            phase = self.phases[self.phase_index]
            self.phase_step += 1
            s = float(smoothstep(self.phase_step / phase.steps))
            for side in SIDES:
                arm = self.state[side]
                if arm.goal is not None:
                    position = arm.position + s * (arm.goal[0] - arm.position)
                    rot = slerp(arm.rot, arm.goal[1], s)
                    arm.q, arm.ik_error = self.arms[side].solve(arm.q, position, rot)
                    self.max_ik_error = max(self.max_ik_error, arm.ik_error)
                arm.gripper = arm.gripper_from + s * (arm.gripper_to - arm.gripper_from)
            if self.phase_step >= phase.steps:
                self.phase_index += 1
                self.phase_step = 0
                self._start_phase()
        left, right = self.state["left"], self.state["right"]
        return np.r_[left.q, left.gripper, right.q, right.gripper].astype(np.float32)


def _normalized_gripper(finger_position: float) -> float:
    from gym_aloha.constants import normalize_puppet_gripper_position

    return float(normalize_puppet_gripper_position(finger_position))


# --- TransferCube ------------------------------------------------------------------------

HANDOVER = np.array([0.0, 0.5, 0.25])  # where the right arm presents the cube
PICK_PITCH = 60.0  # degrees below horizontal for the right arm's grasp
RIGHT_PICK = pitched_down(PICK_PITCH, facing=-1.0, fingers_along=(0.0, -1.0, 0.0))
LEFT_RECEIVE = rotation((1.0, 0.0, 0.0), (0.0, 0.0, 1.0))  # horizontal, fingers open vertically


def _approach_axis(rot: np.ndarray) -> np.ndarray:
    return rot[:, 0]


def transfer_cube_phases() -> list[Phase]:
    back = -_approach_axis(RIGHT_PICK)  # unit vector from the cube back along the approach

    def above_cube(expert):
        return expert.body_position("box") + 0.07 * back + np.array([0, 0, 0.005]), RIGHT_PICK

    def at_cube(expert):
        return expert.body_position("box") + np.array([0.0, 0.0, 0.004]), RIGHT_PICK

    def right_handover(expert):
        return HANDOVER.copy(), RIGHT_PICK

    def left_ready(expert):
        return HANDOVER + np.array([-0.12, 0.0, 0.0]), LEFT_RECEIVE

    def left_at_cube(expert):
        return expert.body_position("box") + np.array([-0.008, 0.0, 0.0]), LEFT_RECEIVE

    def right_away(expert):
        state = expert.state["right"]
        return state.position + 0.08 * back, state.rot

    def left_away(expert):
        state = expert.state["left"]
        return state.position + np.array([-0.06, 0.0, 0.02]), state.rot

    return [
        Phase("reach", 60, left=left_ready, right=above_cube, left_gripper=OPEN, right_gripper=OPEN),
        Phase("descend", 35, right=at_cube),
        Phase("grasp", 20, right_gripper=CLOSED),
        Phase("lift", 55, right=right_handover),
        Phase("settle", 10),
        Phase("approach", 40, left=left_at_cube),
        Phase("left_grasp", 20, left_gripper=CLOSED),
        Phase("release", 20, right_gripper=OPEN),
        Phase("retreat", 35, left=left_away, right=right_away),
        Phase("hold", 10),
    ]


# --- Insertion ---------------------------------------------------------------------------

MEET = np.array([0.0, 0.5, 0.22])  # the two objects meet around here
TOP_DOWN_RIGHT = pitched_down(90.0, facing=-1.0, fingers_along=(0.0, -1.0, 0.0))
TOP_DOWN_LEFT = pitched_down(90.0, facing=1.0, fingers_along=(0.0, 1.0, 0.0))
SOCKET_GRASP_X = -0.025  # the left arm holds the socket behind its centre (its +x end stays free)
PEG_GRASP_X = 0.025  # the right arm holds the peg behind its centre (its -x end goes in)
PEG_HALF_LENGTH, SOCKET_HALF_LENGTH, PIN_HALF_LENGTH = 0.06, 0.06, 0.04
INSERT_DEPTH = 0.012  # how far the peg's tip goes past the pin's end (contact with the pin = success)


def insertion_phases() -> list[Phase]:
    up = np.array([0.0, 0.0, 1.0])

    def grasp_point(body, dx, lift=0.0):
        def target(expert):
            rot = TOP_DOWN_LEFT if body == "socket" else TOP_DOWN_RIGHT
            return expert.body_position(body) + np.array([dx, 0.0, 0.004]) + lift * up, rot

        return target

    def left_lift(expert):
        return MEET + np.array([-0.13, 0.0, 0.0]), TOP_DOWN_LEFT

    def right_lift(expert):
        return MEET + np.array([0.16, 0.0, 0.0]), TOP_DOWN_RIGHT

    def peg_tip_at(offset):
        """Right tool pose that puts the peg's -x tip at socket centre + offset, on the socket's axis."""

        def target(expert):
            socket = expert.body_position("socket")
            socket_axis = expert.body_rotation("socket")[:, 0]
            peg = expert.body_position("peg")
            peg_axis = expert.body_rotation("peg")[:, 0]
            tool = expert.state["right"].position
            tip = peg - PEG_HALF_LENGTH * peg_axis
            goal_tip = socket + offset * socket_axis
            return tool + (goal_tip - tip), TOP_DOWN_RIGHT

        return target

    return [
        Phase(
            "reach",
            70,
            left=grasp_point("socket", SOCKET_GRASP_X, 0.08),
            right=grasp_point("peg", PEG_GRASP_X, 0.08),
            left_gripper=OPEN,
            right_gripper=OPEN,
        ),
        Phase(
            "descend", 35, left=grasp_point("socket", SOCKET_GRASP_X), right=grasp_point("peg", PEG_GRASP_X)
        ),
        Phase("grasp", 20, left_gripper=CLOSED, right_gripper=CLOSED),
        Phase("lift", 60, left=left_lift, right=right_lift),
        Phase("settle", 10),
        Phase("align", 40, right=peg_tip_at(SOCKET_HALF_LENGTH + 0.015)),
        Phase("insert", 50, right=peg_tip_at(PIN_HALF_LENGTH - INSERT_DEPTH)),
        Phase("hold", 15),
    ]


PHASES = {"transfer_cube": transfer_cube_phases, "insertion": insertion_phases}


def make_expert(task: str = "transfer_cube") -> ScriptedExpert:
    if task not in PHASES:
        raise ValueError(f"Unknown task {task!r}; choose one of {sorted(PHASES)}.")
    return ScriptedExpert(task, PHASES[task]())
