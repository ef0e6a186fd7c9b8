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

from lfo.envs.reacher import (MAX_TORQUE, InverseKinematics, arm_geometry, link_mass_properties,
                              observation_joint_velocities, wrap_angle)


def joints_from_observation(obs: np.ndarray, n_joints: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(goal xy, joint angles, joint velocities) from a MultiReacherEnv observation."""
    obs = np.asarray(obs, dtype=np.float64)
    goal = obs[0:2]
    angles = [math.atan2(obs[5], obs[4])] + list(obs[7::2][: n_joints - 1])
    return goal, np.array(angles), observation_joint_velocities(obs)[:n_joints]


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
        self.ik = InverseKinematics(self.n_joints)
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
