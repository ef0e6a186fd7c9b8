"""Scripted reaching experts for MultiReacherEnv: they stand in for the original's pretrained
single-target reaching policy when generating demonstration videos.

Both read only the env's observation (goal, fingertip offset, joint angles and velocities), so
they chain over a goal sequence by themselves: the observation always describes the current goal.

- :class:`ReachingExpert`: inverse kinematics for the goal, then a joint-space velocity profile
  (speed proportional to the remaining joint error, capped at ``max_joint_speed``) tracked by a
  velocity loop scaled by the arm's mass matrix. Moderate speeds on purpose: a subtask must last
  more than 50 frames for the original rejection rule, and the 36-of-40 completion window adds
  ~40 frames to the travel time (about 90 frames per subtask on average).
- :class:`UnderdampedReachingExpert`: the same inverse kinematics with a stiff, lightly damped
  joint PD (damping ratio 0.2): it overshoots and oscillates around each target before settling
  (panel C's "bad policy arm").
"""

import math

import numpy as np

from lfo.envs.reacher import JOINT_LIMIT, MAX_TORQUE, arm_geometry, link_mass_properties


def wrap_angle(angle):
    """Angle(s) wrapped to [-π, π)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def joints_from_observation(obs: np.ndarray, n_joints: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(goal xy, joint angles, joint velocities) from a MultiReacherEnv observation."""
    obs = np.asarray(obs, dtype=np.float64)
    goal = obs[0:2]
    angles = [math.atan2(obs[5], obs[4])] + list(obs[7::2][: n_joints - 1])
    velocities = [obs[6]] + list(obs[8::2][: n_joints - 1])
    return goal, np.array(angles), np.array(velocities)


def mass_matrix(angles: np.ndarray, n_joints: int) -> np.ndarray:
    """Joint-space inertia matrix of the planar arm (links as rods, fingertip as a point mass)."""
    links, tip_offset = arm_geometry(n_joints)
    properties, tip_mass = link_mass_properties(n_joints)
    absolute = np.cumsum(angles)
    joint_xy = np.zeros((n_joints, 2))
    for i in range(1, n_joints):
        joint_xy[i] = joint_xy[i - 1] + links[i - 1] * np.array([math.cos(absolute[i - 1]), math.sin(absolute[i - 1])])

    def point_jacobian(point: np.ndarray, link: int) -> np.ndarray:
        # d(point)/dq_j = z × (point - joint_j) for the joints j at or before the link.
        jacobian = np.zeros((2, n_joints))
        for j in range(link + 1):
            offset = point - joint_xy[j]
            jacobian[:, j] = -offset[1], offset[0]
        return jacobian

    inertia = np.zeros((n_joints, n_joints))
    for i, (mass, _, across) in enumerate(properties):
        direction = np.array([math.cos(absolute[i]), math.sin(absolute[i])])
        linear = point_jacobian(joint_xy[i] + 0.5 * links[i] * direction, i)
        angular = np.zeros(n_joints)
        angular[: i + 1] = 1.0
        inertia += mass * linear.T @ linear + across * np.outer(angular, angular)
    last = n_joints - 1
    tip = joint_xy[last] + tip_offset * np.array([math.cos(absolute[last]), math.sin(absolute[last])])
    tip_jacobian = point_jacobian(tip, last)
    return inertia + tip_mass * tip_jacobian.T @ tip_jacobian


class _InverseKinematics:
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


class ReachingExpert:
    """Well-damped reaching controller (see the module docstring).

    Args:
        n_joints: 2 or 3, as the env.
        max_joint_speed: cap of the planned joint speed (rad/s).
        position_gain: planned joint speed per rad of remaining error (1/s).
        velocity_bandwidth: how fast joint-speed errors are corrected (1/s); the torque is the
            arm's mass matrix times this rate times the speed error, so every joint of a 2- or
            3-joint arm responds alike.
    """

    def __init__(self, n_joints: int = 2, max_joint_speed: float = 2.0, position_gain: float = 4.0,
                 velocity_bandwidth: float = 10.0):
        self.n_joints = int(n_joints)
        self.ik = _InverseKinematics(self.n_joints)
        self.max_joint_speed = float(max_joint_speed)
        self.position_gain = float(position_gain)
        self.velocity_bandwidth = float(velocity_bandwidth)

    def joint_error(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(joint error to the IK solution, joint angles, joint velocities)."""
        goal, angles, velocities = joints_from_observation(obs, self.n_joints)
        desired = self.ik.solve(goal, angles)
        error = desired - angles
        error[0] = wrap_angle(error[0])
        return error, angles, velocities

    def act(self, obs: np.ndarray) -> np.ndarray:
        error, angles, velocities = self.joint_error(obs)
        planned_speed = np.clip(self.position_gain * error, -self.max_joint_speed, self.max_joint_speed)
        torque = mass_matrix(angles, self.n_joints) @ (self.velocity_bandwidth * (planned_speed - velocities))
        return np.clip(torque / MAX_TORQUE, -1.0, 1.0).astype(np.float32)

    __call__ = act


class UnderdampedReachingExpert(ReachingExpert):
    """Joint PD with little damping: overshoots and oscillates around each target before settling.

    The torque is the mass matrix times ``ω² · error - 2ζω · velocity``, so each joint behaves like
    a spring-mass-damper of natural frequency ω and damping ratio ζ < 1 (under-damped).

    Args:
        natural_frequency: ω (rad/s).
        damping_ratio: ζ (1 would be critical damping).
    """

    def __init__(self, n_joints: int = 2, natural_frequency: float = 5.0, damping_ratio: float = 0.2):
        super().__init__(n_joints)
        self.natural_frequency = float(natural_frequency)
        self.damping_ratio = float(damping_ratio)

    def act(self, obs: np.ndarray) -> np.ndarray:
        error, angles, velocities = self.joint_error(obs)
        omega = self.natural_frequency
        acceleration = omega**2 * error - 2.0 * self.damping_ratio * omega * velocities
        torque = mass_matrix(angles, self.n_joints) @ acceleration
        return np.clip(torque / MAX_TORQUE, -1.0, 1.0).astype(np.float32)

    __call__ = act


EXPERTS = {"pd": ReachingExpert, "underdamped": UnderdampedReachingExpert}


def make_expert(name: str, n_joints: int = 2):
    """Expert by name: ``pd`` (good) or ``underdamped`` (bad policy)."""
    if name not in EXPERTS:
        raise ValueError(f"unknown expert {name!r} (expected one of {sorted(EXPERTS)})")
    return EXPERTS[name](n_joints=n_joints)
