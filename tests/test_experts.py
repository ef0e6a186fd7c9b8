"""Scripted experts: they solve the goal sequence within the original rejection rule; the bad
expert overshoots."""

import numpy as np
import pytest

from lfo.envs.experts import ReachingExpert, UnderdampedReachingExpert, make_expert, mass_matrix
from lfo.envs.reacher import InverseKinematics, MultiReacherEnv, fingertip_position


def run_demo(env, expert, seed, goal_sequence, max_frames=500, min_start_distance=0.15):
    """Subtask lengths and, per subtask, whether the fingertip left the radius after entering."""
    obs, info = env.reset(seed=seed, options={"goal_sequence": goal_sequence, "min_start_distance": min_start_distance})
    lengths, overshoots = [], []
    length, entered, overshoot = 0, False, False
    for _ in range(max_frames):
        obs, _, terminated, _, info = env.step(expert.act(obs))
        length += 1
        if info["subtask_completed"]:
            lengths.append(length)
            overshoots.append(overshoot)
            length, entered, overshoot = 0, False, False
        elif info["distance"] < env.completion_radius:
            entered = True
        elif entered:
            overshoot = True
        if terminated:
            return lengths, overshoots, True
    return lengths, overshoots, False


def accepted(lengths, finished):
    """The original rule: finished within 500 frames and every subtask longer than 50 frames."""
    return finished and min(lengths) > 50


@pytest.mark.parametrize("n_joints", [2, 3])
def test_expert_demos_pass_the_rejection_rule(n_joints):
    env = MultiReacherEnv(n_joints=n_joints)
    expert = ReachingExpert(n_joints=n_joints)
    results = [run_demo(env, expert, seed, goal_sequence=[seed % 4, (seed + 1) % 4, (seed + 2) % 4]) for seed in range(8)]
    env.close()
    assert all(accepted(lengths, finished) for lengths, _, finished in results), results
    # Well damped: no subtask leaves the radius once inside.
    assert sum(any(o) for _, o, _ in results) <= 1


def test_underdamped_expert_overshoots_but_finishes():
    env = MultiReacherEnv()
    bad, good = UnderdampedReachingExpert(), ReachingExpert()
    bad_results = [run_demo(env, bad, seed, goal_sequence=[0, 1]) for seed in range(6)]
    good_results = [run_demo(env, good, seed, goal_sequence=[0, 1]) for seed in range(6)]
    env.close()
    bad_overshoots = sum(sum(o) for _, o, _ in bad_results)
    good_overshoots = sum(sum(o) for _, o, _ in good_results)
    assert bad_overshoots >= 10 and good_overshoots <= 1  # of 12 subtasks each
    assert sum(finished for *_, finished in bad_results) >= 5


@pytest.mark.parametrize("n_joints", [2, 3])
def test_inverse_kinematics_reaches_points_in_the_workspace(n_joints):
    ik = InverseKinematics(n_joints)
    rng = np.random.default_rng(0)
    for _ in range(50):
        # Targets lie at 0.16..0.21; the 3-joint IK (equal distal bends) reaches down to ~0.08.
        radius, angle = rng.uniform(0.1, 0.2099), rng.uniform(-np.pi, np.pi)
        point = radius * np.array([np.cos(angle), np.sin(angle)])
        angles = ik.solve(point, rng.uniform(-3, 3, n_joints))
        np.testing.assert_allclose(fingertip_position(angles, n_joints), point, atol=1e-6)
        assert np.all(np.abs(angles[1:]) <= 3.0)


@pytest.mark.parametrize("n_joints", [2, 3])
def test_mass_matrix_matches_pybullet(n_joints):
    env = MultiReacherEnv(n_joints=n_joints)
    env.reset(seed=1)
    angles = list(env._angles)
    expected = np.array(env._client.calculateMassMatrix(env._arm, angles))
    env.close()
    # The fingertip sphere's own rotational inertia (~1e-6) is left out of the analytic matrix.
    np.testing.assert_allclose(mass_matrix(np.array(angles), n_joints), expected, atol=5e-6)


def test_make_expert_names():
    assert isinstance(make_expert("pd", 3), ReachingExpert) and make_expert("pd", 3).n_joints == 3
    assert isinstance(make_expert("underdamped"), UnderdampedReachingExpert)
    with pytest.raises(ValueError, match="unknown expert"):
        make_expert("perfect")


@pytest.mark.slow
@pytest.mark.parametrize("n_joints", [2, 3])
def test_expert_acceptance_rate_over_200_demos(n_joints):
    env = MultiReacherEnv(n_joints=n_joints, render_mode=None)
    expert = ReachingExpert(n_joints=n_joints)
    rng = np.random.default_rng(0)
    results = [run_demo(env, expert, seed, goal_sequence=list(rng.permutation(4)[:2])) for seed in range(200)]
    env.close()
    acceptance = np.mean([accepted(lengths, finished) for lengths, _, finished in results])
    assert acceptance >= 0.98, acceptance
