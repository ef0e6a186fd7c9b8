"""MultiReacherEnv: a planar 2- or 3-joint arm reaching coloured targets in sequence (pybullet).

Rebuild of the original implementation's Roboschool multi-target reacher (REFERENCE §2):

- Arm: links of length 0.1 (two joints) with a fingertip sphere 0.11 from the last joint,
  capsule radius 0.015; joint 0 unlimited, the others limited to ±3.0 rad, all starting
  uniform in (-π, π) (clipped to the limits). The three-joint arm keeps the same reach
  (0.21): three links of 0.2/3 and the fingertip 0.01 beyond the last one.
- Physics: pybullet DIRECT with one ``BulletClient`` per env, gravity 0, timestep 0.0165 s,
  one simulation step per env step, torque = 0.05 · clip(a, -1, 1) (TORQUE_CONTROL after the
  default velocity motors are switched off). No joint or link damping: whatever damping
  there is comes from the controller.
- Masses: capsules and fingertip of density 1000 (MuJoCo's default, as in the original MJCF);
  the arm has no collision partners (nothing else collides).
- Observation (for the current goal): goal x, y; fingertip - goal dx, dy; cos θ0, sin θ0, θ̇0,
  then θi, θ̇i for each further joint (9-d, 11-d with 3 joints), inside its Box bounds (the
  arena, pybullet's 100 rad/s joint-speed cap).
- Targets: visual-only spheres (radius 0.025), one per quadrant (placement in
  :meth:`MultiReacherEnv._sample_targets`).
- Camera: top-down, eye (0, 0, 0.3) looking at (0, 0, 0.01), field of view 80° so the whole
  reachable disc (targets included) fills the 64×64 image; TinyRenderer, headless, no shadows,
  light from above. The ground is the image background (see ``render``); the arena border at
  ±0.3 lies outside this view.

Reward (ground truth, for RL baselines): ``100 · (d_t - d_{t+1}) - 0.01 · |a|²`` with ``d`` the
fingertip distance to the goal pursued during the step (on the step that completes a subtask
the progress is still measured towards the goal just completed).

Subtask completion: the fingertip is within ``completion_radius`` of the current goal on at
least ``completion_count`` of the last ``completion_window`` frames of this subtask (the
window starts empty at each subtask, so a subtask lasts at least ``completion_count`` steps).

``reset(options=...)`` accepts (all optional, gymnasium's standard channel for per-episode
settings): ``colors`` (RGB triples, one per target), ``goal_sequence`` (target indices),
``min_start_distance`` (resample the start pose until the fingertip is at least this far from
the first goal; default 0 = the original start distribution) and ``start_near_target`` (a target
index: the arm starts at rest with the fingertip at a uniform point within ``completion_radius``
of that target, the elbow on a random side; how a later subtask starts when the previous one has
just been completed).

``scene()`` is what a frame shows (joint angles, targets' positions and colours) in a few hundred
bytes; ``render_scene`` of another env (``scene_renderer()``) turns it into the same pixels, so
frames can be rendered in another process (``ppo.worker_renders``).
"""

import functools
import math
import os
import tempfile
from collections import deque
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pybullet
from gymnasium import spaces
from pybullet_utils import bullet_client

from lfo.envs.colors import color_rgb

TIMESTEP = 0.0165
MAX_TORQUE = 0.05
CAPSULE_RADIUS = 0.015
FINGERTIP_RADIUS = 0.015
TARGET_RADIUS = 0.025
ARM_HEIGHT = 0.01
JOINT_LIMIT = 3.0
ARENA_HALF_SIZE = 0.3
REACH = 0.21
MAX_JOINT_SPEED = 100.0  # rad/s, pybullet's cap (also the URDF's velocity limit)
TARGET_MIN_RADIUS = REACH / 1.3
CAMERA_EYE = (0.0, 0.0, 0.3)
CAMERA_TARGET = (0.0, 0.0, 0.01)
CAMERA_FOV_DEG = 80.0
DENSITY = 1000.0  # kg/m³, MuJoCo's default, as in the original MJCF
ARM_RGBA = (0.0, 0.4, 0.6, 1.0)
FINGERTIP_RGBA = (0.0, 0.8, 0.6, 1.0)
GROUND_RGB = (229, 229, 229)  # the original's ground, rgba 0.9 0.9 0.9, as TinyRenderer lit it
BORDER_RGBA = (0.9, 0.4, 0.6, 1.0)


def arm_geometry(n_joints: int) -> tuple[tuple[float, ...], float]:
    """(link lengths, fingertip offset beyond the last joint) for an arm of total reach 0.21."""
    if n_joints == 2:
        return (0.1, 0.1), 0.11
    if n_joints == 3:
        link = 0.2 / 3
        return (link, link, link), link + 0.01
    raise ValueError(f"n_joints must be 2 or 3, got {n_joints}")


def fingertip_position(joint_angles: np.ndarray, n_joints: int) -> np.ndarray:
    """Planar forward kinematics: fingertip (x, y) for joint angles (n_joints,)."""
    links, tip_offset = arm_geometry(n_joints)
    lengths = np.array(links[:-1] + (tip_offset,))
    absolute = np.cumsum(joint_angles)
    return np.array([np.sum(lengths * np.cos(absolute)), np.sum(lengths * np.sin(absolute))])


def wrap_angle(angle):
    """Angle(s) wrapped to [-π, π)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


class InverseKinematics:
    """Joint angles that put the fingertip on a point, nearest the current configuration.

    Two joints: the analytic two-link solution (elbow left/right). Three joints: the two distal
    joints bend by the same angle φ (a one-parameter family, so the solution is unique up to the
    sign of φ), φ found by bisection on the reach, which decreases monotonically in φ on [0, 3] (the
    joint limit). Its reach is 0.08..0.21; targets lie at 0.16..0.21.
    """

    def __init__(self, n_joints: int):
        self.n_joints = n_joints
        links, tip_offset = arm_geometry(n_joints)
        self.lengths = np.array(links[:-1] + (tip_offset,))
        self.max_reach = float(self.lengths.sum())
        self._bend_cache: dict[float, float] = {}

    def _chain_point(self, bend: float) -> complex:
        """Fingertip as a complex number with joint 0 at angle 0 and every distal joint at ``bend``."""
        return sum(length * np.exp(1j * bend * i) for i, length in enumerate(self.lengths))

    def _bend_for_reach(self, reach: float) -> float:
        if self.n_joints == 2:  # law of cosines
            l1, l2 = self.lengths
            return math.acos(np.clip((reach**2 - l1**2 - l2**2) / (2 * l1 * l2), math.cos(JOINT_LIMIT), 1.0))
        if reach in self._bend_cache:  # the goal, hence its reach, is fixed for a whole subtask
            return self._bend_cache[reach]
        if len(self._bend_cache) > 1024:
            self._bend_cache.clear()
        low, high = 0.0, JOINT_LIMIT
        for _ in range(40):
            middle = 0.5 * (low + high)
            if abs(self._chain_point(middle)) > reach:
                low = middle
            else:
                high = middle
        self._bend_cache[reach] = 0.5 * (low + high)
        return self._bend_cache[reach]

    def solve(self, point: np.ndarray, current: np.ndarray) -> np.ndarray:
        reach = float(np.clip(np.hypot(*point), abs(self._chain_point(JOINT_LIMIT)) + 1e-6, self.max_reach - 1e-6))
        bend = self._bend_for_reach(reach)
        candidates = []
        for signed_bend in (bend, -bend):
            chain = self._chain_point(signed_bend)
            base = math.atan2(point[1], point[0]) - math.atan2(chain.imag, chain.real)
            candidates.append(np.array([base] + [signed_bend] * (self.n_joints - 1)))
        # Nearest in joint space; joint 0 is unlimited, so its error is wrapped.
        def cost(q):
            error = q - current
            error[0] = wrap_angle(error[0])
            return float(np.sum(error**2))
        return min(candidates, key=cost)


def state_dim(n_joints: int, n_targets: int) -> int:
    """Length of :meth:`MultiReacherEnv.get_state`."""
    return 2 * n_joints + 2 + 2 * n_targets


def link_mass_properties(n_joints: int) -> tuple[list[tuple[float, float, float]], float]:
    """Per link (mass, principal inertia along the link, across it), and the fingertip's mass.

    Capsules of density 1000 with the inertia of a cylinder of the same length (the caps'
    contribution is negligible); the link's centre of mass is at its middle.
    """
    links, _ = arm_geometry(n_joints)
    properties = []
    for length in links:
        volume = math.pi * CAPSULE_RADIUS**2 * length + 4.0 / 3.0 * math.pi * CAPSULE_RADIUS**3
        mass = DENSITY * volume
        along = 0.5 * mass * CAPSULE_RADIUS**2
        across = mass * (3 * CAPSULE_RADIUS**2 + length**2) / 12.0
        properties.append((mass, along, across))
    fingertip_mass = DENSITY * 4.0 / 3.0 * math.pi * FINGERTIP_RADIUS**3
    return properties, fingertip_mass


def _arm_urdf(n_joints: int) -> str:
    """URDF of the planar arm: base at the origin, revolute z joints, fingertip on a fixed joint."""
    links, tip_offset = arm_geometry(n_joints)
    rgba = " ".join(str(c) for c in ARM_RGBA)
    tip_rgba = " ".join(str(c) for c in FINGERTIP_RGBA)
    parts = ['<?xml version="1.0"?>', '<robot name="reacher">', '<link name="base"><inertial><mass value="0"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial></link>']
    parent = "base"
    joint_origin = f"0 0 {ARM_HEIGHT}"
    mass_properties, tip_mass = link_mass_properties(n_joints)
    for i, (length, (mass, along, across)) in enumerate(zip(links, mass_properties)):
        ixx, iyy, izz = along, across, across
        # The capsule's axis is z in URDF; pitch by π/2 to lay it along the link's x axis.
        geometry = f'<origin xyz="{length / 2} 0 0" rpy="0 1.5707963267948966 0"/><geometry><capsule radius="{CAPSULE_RADIUS}" length="{length}"/></geometry>'
        parts.append(
            f'<link name="link{i}">'
            f'<inertial><origin xyz="{length / 2} 0 0"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx}" iyy="{iyy}" izz="{izz}" ixy="0" ixz="0" iyz="0"/></inertial>'
            f'<visual>{geometry}<material name="arm{i}"><color rgba="{rgba}"/></material></visual>'
            f"<collision>{geometry}</collision></link>"
        )
        kind = "continuous" if i == 0 else "revolute"
        limit = "" if i == 0 else f'<limit lower="{-JOINT_LIMIT}" upper="{JOINT_LIMIT}" effort="1" velocity="{MAX_JOINT_SPEED}"/>'
        parts.append(
            f'<joint name="joint{i}" type="{kind}"><parent link="{parent}"/><child link="link{i}"/>'
            f'<origin xyz="{joint_origin}"/><axis xyz="0 0 1"/>{limit}'
            '<dynamics damping="0" friction="0"/></joint>'
        )
        parent = f"link{i}"
        joint_origin = f"{length} 0 0"
    tip_inertia = 0.4 * tip_mass * FINGERTIP_RADIUS**2
    parts.append(
        '<link name="fingertip">'
        f'<inertial><mass value="{tip_mass}"/><inertia ixx="{tip_inertia}" iyy="{tip_inertia}" izz="{tip_inertia}" ixy="0" ixz="0" iyz="0"/></inertial>'
        f'<visual><geometry><sphere radius="{FINGERTIP_RADIUS}"/></geometry><material name="tip"><color rgba="{tip_rgba}"/></material></visual>'
        f'<collision><geometry><sphere radius="{FINGERTIP_RADIUS}"/></geometry></collision></link>'
    )
    parts.append(
        f'<joint name="fingertip_joint" type="fixed"><parent link="{parent}"/><child link="fingertip"/>'
        f'<origin xyz="{tip_offset} 0 0"/></joint>'
    )
    parts.append("</robot>")
    return "\n".join(parts)


class _BulletClient(bullet_client.BulletClient):
    """pybullet's client, whose ``__del__`` fails when it runs during interpreter shutdown (``os``
    is already gone) for an env nobody closed; the physics server goes with the process anyway."""

    def __del__(self):
        try:
            super().__del__()
        except Exception:
            pass


def observation_joint_velocities(obs: np.ndarray) -> np.ndarray:
    """Joint velocities ``(..., n_joints)`` from policy observations ``(..., 5 + 2 n_joints)``
    (:meth:`MultiReacherEnv._observation`'s layout: θ̇0 at 6, then each further joint's angle, velocity)."""
    return np.asarray(obs)[..., 6::2]


class MultiReacherEnv(gym.Env):
    """Reach ``goal_sequence``'s targets in order; observation for the current goal.

    Args:
        n_targets: targets shown (at most 4: one per quadrant).
        colors: RGB triples in [0, 1], one per target (default: palette colours 0..n_targets-1).
        goal_sequence: target indices, reached in this order.
        n_joints: 2 (the original arm) or 3 (same reach).
        completion_radius / completion_window / completion_count: subtask completion rule.
        image_size: side of the rendered square image.
        render_mode: only "rgb_array".
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / TIMESTEP))}

    def __init__(
        self,
        n_targets: int = 4,
        colors=None,
        goal_sequence=(0, 1),
        n_joints: int = 2,
        completion_radius: float = 0.05,
        completion_window: int = 40,
        completion_count: int = 36,
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
    ):
        if not 1 <= n_targets <= 4:
            raise ValueError(f"n_targets must be in 1..4 (one target per quadrant), got {n_targets}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        if not 1 <= completion_count <= completion_window:
            raise ValueError(
                f"completion_count must be in 1..completion_window ({completion_window}), got {completion_count}"
            )
        if completion_radius <= 0 or image_size < 8:
            raise ValueError(f"need completion_radius > 0 and image_size >= 8, got {completion_radius}, {image_size}")
        self.n_targets = int(n_targets)
        self.n_joints = int(n_joints)
        self.link_lengths, self.fingertip_offset = arm_geometry(self.n_joints)
        self.completion_radius = float(completion_radius)
        self.completion_window = int(completion_window)
        self.completion_count = int(completion_count)
        self.image_size = int(image_size)
        self.render_mode = render_mode
        if colors is None:
            colors = [color_rgb(i) for i in range(self.n_targets)]
        self._colors = self._check_colors(colors)
        self._goal_sequence = self._check_goal_sequence(goal_sequence)

        # Bounds: arena, offsets across it, cos/sin, pybullet's joint-speed cap, joint angles.
        high = [ARENA_HALF_SIZE] * 2 + [2 * ARENA_HALF_SIZE] * 2 + [1.0, 1.0, MAX_JOINT_SPEED]
        high += [math.pi, MAX_JOINT_SPEED] * (self.n_joints - 1)
        high = np.asarray(high, dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.n_joints,), dtype=np.float32)

        self._client = None
        self._ik = InverseKinematics(self.n_joints)  # for start_near_target
        self._connect()
        self._target_positions = np.zeros((self.n_targets, 2))
        self._subtask = 0
        self._inside_history: deque = deque(maxlen=self.completion_window)
        self._done = False
        self._last_distance = 0.0

    # ----------------------------------------------------------------- construction
    def _check_colors(self, colors) -> np.ndarray:
        array = np.asarray(colors, dtype=np.float64)
        if array.shape != (self.n_targets, 3) or np.any(array < 0) or np.any(array > 1):
            raise ValueError(f"colors must be {self.n_targets} RGB triples in [0, 1], got {colors!r}")
        return array

    def _check_goal_sequence(self, goal_sequence) -> tuple[int, ...]:
        sequence = tuple(int(g) for g in goal_sequence)
        if not sequence or any(not 0 <= g < self.n_targets for g in sequence):
            raise ValueError(f"goal_sequence must be non-empty target indices in 0..{self.n_targets - 1}, got {goal_sequence!r}")
        return sequence

    def _connect(self) -> None:
        client = _BulletClient(connection_mode=pybullet.DIRECT)
        self._client = client
        client.setGravity(0, 0, 0)
        client.setTimeStep(TIMESTEP)
        client.setPhysicsEngineParameter(numSubSteps=0)

        # No ground body: TinyRenderer spends two thirds of a frame shading a plane that fills
        # the image, so render() paints the background (depth = far plane) in the ground's colour.
        border_long = client.createVisualShape(
            client.GEOM_BOX, halfExtents=[ARENA_HALF_SIZE + 0.02, 0.02, 0.01], rgbaColor=BORDER_RGBA
        )
        border_wide = client.createVisualShape(
            client.GEOM_BOX, halfExtents=[0.02, ARENA_HALF_SIZE + 0.02, 0.01], rgbaColor=BORDER_RGBA
        )
        for x, y, shape in [(0, ARENA_HALF_SIZE, border_long), (0, -ARENA_HALF_SIZE, border_long),
                            (ARENA_HALF_SIZE, 0, border_wide), (-ARENA_HALF_SIZE, 0, border_wide)]:
            client.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, basePosition=[x, y, 0.01])

        # loadURDF needs a file; write the generated URDF to a private temporary file.
        with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as urdf_file:
            urdf_file.write(_arm_urdf(self.n_joints))
        try:
            self._arm = client.loadURDF(
                urdf_file.name, useFixedBase=True, flags=client.URDF_USE_INERTIA_FROM_FILE
            )
        finally:
            os.unlink(urdf_file.name)
        self._joints = list(range(self.n_joints))
        self._fingertip_link = self.n_joints
        for link in range(-1, client.getNumJoints(self._arm)):
            # The arm touches nothing (targets are visual-only): no contacts, no passive damping.
            client.setCollisionFilterGroupMask(self._arm, link, 0, 0)
            client.changeDynamics(self._arm, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0)
        # Switch off the default velocity motors so TORQUE_CONTROL drives the joints.
        client.setJointMotorControlArray(
            self._arm, self._joints, client.VELOCITY_CONTROL, forces=[0.0] * self.n_joints
        )

        self._target_bodies = []
        for i in range(self.n_targets):
            shape = client.createVisualShape(
                client.GEOM_SPHERE, radius=TARGET_RADIUS, rgbaColor=list(self._colors[i]) + [1.0]
            )
            self._target_bodies.append(
                client.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, basePosition=[0, 0, ARM_HEIGHT])
            )
        self._view_matrix = client.computeViewMatrix(CAMERA_EYE, CAMERA_TARGET, [0, 1, 0])
        self._projection_matrix = client.computeProjectionMatrixFOV(CAMERA_FOV_DEG, 1.0, 0.01, 1.0)

    # ----------------------------------------------------------------- episode
    @property
    def goal_sequence(self) -> tuple[int, ...]:
        return self._goal_sequence

    @property
    def target_positions(self) -> np.ndarray:
        """(n_targets, 2) target positions of this episode."""
        return self._target_positions.copy()

    def _sample_targets(self) -> np.ndarray:
        """One target per quadrant-sized sector: REFERENCE §2's placement rule."""
        rng = self.np_random
        start = rng.uniform(0.0, math.pi / 6)
        sides = rng.permutation(4)[: self.n_targets]
        positions = np.zeros((self.n_targets, 2))
        for i, side in enumerate(sides):
            angle = rng.uniform(start + math.pi * (1 / 6 + side / 2), start + math.pi * (1 / 3 + side / 2))
            radius = rng.uniform(TARGET_MIN_RADIUS, REACH)
            positions[i] = radius * math.cos(angle), radius * math.sin(angle)
        return positions

    def _sample_start_pose(self) -> np.ndarray:
        angles = self.np_random.uniform(-math.pi, math.pi, size=self.n_joints)
        angles[1:] = np.clip(angles[1:], -JOINT_LIMIT, JOINT_LIMIT)
        return angles

    def _pose_near(self, point: np.ndarray) -> np.ndarray:
        """Joint angles with the fingertip at a uniform point of the completion disc around ``point``;
        of the IK's two solutions, the one nearer a random pose (so either elbow side)."""
        radius = self.completion_radius * math.sqrt(self.np_random.uniform())
        angle = self.np_random.uniform(-math.pi, math.pi)
        goal = np.asarray(point) + radius * np.array([math.cos(angle), math.sin(angle)])
        return self._ik.solve(goal, self._sample_start_pose())

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        known = {"colors", "goal_sequence", "min_start_distance", "start_near_target"}
        unknown = set(options) - known
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)} (expected some of {sorted(known)})")
        if "colors" in options:
            self._paint_targets(self._check_colors(options["colors"]))
        if "goal_sequence" in options:
            self._goal_sequence = self._check_goal_sequence(options["goal_sequence"])
        min_start_distance = float(options.get("min_start_distance", 0.0))

        start_near = options.get("start_near_target")
        if start_near is not None and not 0 <= int(start_near) < self.n_targets:
            raise ValueError(f"reset option start_near_target: expected a target index in 0..{self.n_targets - 1}, "
                             f"got {start_near!r}")

        self._target_positions = self._sample_targets()
        if start_near is not None:
            angles = self._pose_near(self._target_positions[int(start_near)])
        else:
            first_goal = self._target_positions[self._goal_sequence[0]]
            for _ in range(1000):
                angles = self._sample_start_pose()
                if np.linalg.norm(fingertip_position(angles, self.n_joints) - first_goal) >= min_start_distance:
                    break
            else:
                raise RuntimeError(f"no start pose with the fingertip {min_start_distance} from the first goal")
        self.set_arm_pose(angles)
        self._place_targets(self._target_positions)

        self._subtask = 0
        self._inside_history.clear()
        self._done = False
        self._last_distance = self._distance()
        return self._observation(), self._info(subtask_completed=False)

    def _paint_targets(self, colors: np.ndarray) -> None:
        self._colors = colors
        for body, rgb in zip(self._target_bodies, colors):
            self._client.changeVisualShape(body, -1, rgbaColor=list(rgb) + [1.0])

    def _place_targets(self, positions: np.ndarray) -> None:
        self._target_positions = positions
        for body, (x, y) in zip(self._target_bodies, positions):
            self._client.resetBasePositionAndOrientation(body, [x, y, ARM_HEIGHT], [0, 0, 0, 1])

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called after the episode terminated; call reset() first")
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n_joints), -1.0, 1.0)
        self._client.setJointMotorControlArray(
            self._arm, self._joints, self._client.TORQUE_CONTROL, forces=list(MAX_TORQUE * action)
        )
        self._client.stepSimulation()
        self._read_joints()

        distance = self._distance()
        reward = 100.0 * (self._last_distance - distance) - 0.01 * float(np.sum(action**2))
        self._inside_history.append(distance < self.completion_radius)
        subtask_completed = sum(self._inside_history) >= self.completion_count
        if subtask_completed:
            if self._subtask + 1 < len(self._goal_sequence):
                self._subtask += 1
                self._inside_history.clear()
                distance = self._distance()
            else:
                self._done = True
        self._last_distance = distance
        return self._observation(), float(reward), self._done, False, self._info(subtask_completed)

    # ----------------------------------------------------------------- views of the state
    def _read_joints(self) -> None:
        states = self._client.getJointStates(self._arm, self._joints)
        self._angles = np.array([s[0] for s in states])
        self._velocities = np.array([s[1] for s in states])
        self._fingertip = fingertip_position(self._angles, self.n_joints)

    @property
    def fingertip(self) -> np.ndarray:
        """Fingertip (x, y), from the joint angles read after the last reset/step."""
        return self._fingertip.copy()

    @property
    def current_target(self) -> int:
        return self._goal_sequence[self._subtask]

    def _distance(self) -> float:
        return float(np.linalg.norm(self._fingertip - self._target_positions[self.current_target]))

    def _observation(self) -> np.ndarray:
        goal = self._target_positions[self.current_target]
        to_goal = self._fingertip - goal
        obs = [goal[0], goal[1], to_goal[0], to_goal[1],
               math.cos(self._angles[0]), math.sin(self._angles[0]), self._velocities[0]]
        for angle, velocity in zip(self._angles[1:], self._velocities[1:]):
            obs += [angle, velocity]
        obs = np.asarray(obs, dtype=np.float32)
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def _info(self, subtask_completed: bool) -> dict:
        return {
            "subtask": self._subtask,
            "target": self.current_target,
            "subtask_completed": bool(subtask_completed),
            "is_success": self._done,
            "distance": self._distance(),
        }

    def get_state(self) -> np.ndarray:
        """Flat float32 state: joint angles (n_joints), joint velocities (n_joints),
        fingertip x, y, then target x, y for each target (2 · n_targets)."""
        return np.concatenate(
            [self._angles, self._velocities, self._fingertip, self._target_positions.ravel()]
        ).astype(np.float32)

    def set_arm_pose(self, angles, velocities=None) -> None:
        """Puts the arm at joint ``angles`` (and ``velocities``, default 0) without stepping the
        physics, for probing a reward at chosen states; the targets and the episode stay as they are."""
        angles = np.asarray(angles, dtype=np.float64).reshape(self.n_joints)
        velocities = np.zeros(self.n_joints) if velocities is None else np.asarray(velocities, np.float64).reshape(self.n_joints)
        for joint, angle, velocity in zip(self._joints, angles, velocities):
            self._client.resetJointState(self._arm, joint, float(angle), float(velocity))
        self._read_joints()

    @property
    def goal_distance(self) -> float:
        """Fingertip distance to the current goal's target."""
        return self._distance()

    @property
    def state_dim(self) -> int:
        return state_dim(self.n_joints, self.n_targets)

    def render(self):
        if self.render_mode is None:
            return None
        _, _, rgba, depth, _ = self._client.getCameraImage(
            self.image_size,
            self.image_size,
            viewMatrix=self._view_matrix,
            projectionMatrix=self._projection_matrix,
            renderer=self._client.ER_TINY_RENDERER,
            shadow=0,
            lightDirection=[0, 0, 1],
            flags=self._client.ER_NO_SEGMENTATION_MASK,
        )
        shape = (self.image_size, self.image_size)
        frame = np.array(np.asarray(rgba, dtype=np.uint8).reshape(*shape, 4)[:, :, :3])
        frame[np.asarray(depth).reshape(shape) >= 1.0] = GROUND_RGB
        return frame

    # ----------------------------------------------------------------- rendering elsewhere
    def scene(self) -> np.ndarray:
        """What :meth:`render` shows, as one float64 vector: joint angles (n_joints), target x, y
        (2 · n_targets), target colours RGB (3 · n_targets). A few hundred bytes where a frame is
        12 KB: another process can render it with :meth:`render_scene` of :meth:`scene_renderer`'s env."""
        return np.concatenate([self._angles, self._target_positions.ravel(), self._colors.ravel()])

    @property
    def scene_size(self) -> int:
        return self.n_joints + 5 * self.n_targets

    def scene_renderer(self) -> Callable[[], "MultiReacherEnv"]:
        """A picklable constructor of an env that renders this env's :meth:`scene` s."""
        return functools.partial(type(self), n_targets=self.n_targets, n_joints=self.n_joints,
                                 image_size=self.image_size, render_mode="rgb_array")

    def render_scene(self, scene) -> np.ndarray:
        """The frame :meth:`render` gave when :meth:`scene` was ``scene`` (the same pixels). It
        puts this env's arm and targets there: for an env that only renders, not for one in an episode."""
        scene = np.array(scene, dtype=np.float64)  # a copy: this env keeps parts of it
        joints, targets = self.n_joints, self.n_targets
        if scene.shape != (self.scene_size,):
            raise ValueError(f"render_scene: expected a scene of {joints} joint angles and {targets} targets' "
                             f"x, y and RGB, shape ({self.scene_size},), got shape {scene.shape}")
        angles, positions, colors = np.split(scene, [joints, joints + 2 * targets])
        colors, positions = colors.reshape(targets, 3), positions.reshape(targets, 2)
        # the targets change once an episode: move or repaint them only then
        if not np.array_equal(colors, self._colors):
            self._paint_targets(colors)
        if not np.array_equal(positions, self._target_positions):
            self._place_targets(positions)
        self.set_arm_pose(angles)
        return self.render()

    def close(self):
        if self._client is not None:
            try:
                self._client.disconnect()
            finally:
                self._client = None
        super().close()

    def __del__(self):
        # BulletClient disconnects on deletion too; this only makes it explicit and safe.
        try:
            self.close()
        except Exception:
            pass
