"""MultiReacherEnv: API checks, determinism, physics/geometry facts of REFERENCE §2."""

import colorsys
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import lfo.envs
from lfo.envs.colors import META_TRAIN_COLORS, N_COLORS, PALETTE, UNSEEN_COLORS, color_rgb
from lfo.envs.reacher import InverseKinematics
from lfo.envs.reacher import REACH, TARGET_MIN_RADIUS, MultiReacherEnv, fingertip_position


@pytest.fixture
def make_env():
    envs = []

    def make(**kwargs):
        env = MultiReacherEnv(**kwargs)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


@pytest.mark.parametrize("n_joints", [2, 3])
def test_gymnasium_check_env(make_env, n_joints):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        # Through gym.make: the checker needs the spec to try the render modes.
        env = gym.make(lfo.envs.ENV_ID, n_joints=n_joints).unwrapped
        try:
            check_env(env, skip_render_check=False)
        finally:
            env.close()


@pytest.mark.parametrize("n_joints", [2, 3])
def test_sb3_check_env(make_env, n_joints):
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(make_env(n_joints=n_joints), warn=True)


def test_registered_with_gymnasium():
    env = gym.make(lfo.envs.ENV_ID, n_joints=3, goal_sequence=(2, 0))
    obs, info = env.reset(seed=0)
    assert obs.shape == (11,) and env.action_space.shape == (3,)
    assert info["target"] == 2 and env.spec.max_episode_steps == 500
    env.close()


def _rollout(env, seed, n_steps=60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    observations, states, frames = [obs], [env.get_state()], [env.render()]
    for _ in range(n_steps):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        observations.append(obs)
        states.append(env.get_state())
        frames.append(env.render())
    return np.stack(observations), np.stack(states), np.stack(frames)


@pytest.mark.parametrize("n_joints", [2, 3])
def test_same_seed_gives_identical_states_and_frames(make_env, n_joints):
    first = _rollout(make_env(n_joints=n_joints), seed=7)
    second = _rollout(make_env(n_joints=n_joints), seed=7)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
    other = _rollout(make_env(n_joints=n_joints), seed=8)
    assert not np.array_equal(first[1], other[1])
    assert not np.array_equal(first[2], other[2])


def test_close_twice_is_safe(make_env):
    env = make_env()
    env.reset(seed=0)
    env.close()
    env.close()


def test_several_envs_in_one_process_are_independent(make_env):
    busy, quiet, reference = make_env(), make_env(), make_env()
    for env in (busy, quiet, reference):
        env.reset(seed=3)
    for _ in range(30):
        busy.step(np.ones(2, dtype=np.float32))
        quiet.step(np.zeros(2, dtype=np.float32))
        reference.step(np.zeros(2, dtype=np.float32))
    np.testing.assert_array_equal(quiet.get_state(), reference.get_state())
    assert not np.array_equal(busy.get_state(), quiet.get_state())
    np.testing.assert_array_equal(quiet.render(), reference.render())


@pytest.mark.parametrize("n_joints", [2, 3])
def test_fingertip_kinematics_match_pybullet(make_env, n_joints):
    env = make_env(n_joints=n_joints)
    env.reset(seed=1)
    for _ in range(20):
        env.step(env.action_space.sample())
    link_state = env._client.getLinkState(env._arm, env._fingertip_link, computeForwardKinematics=True)
    np.testing.assert_allclose(env.fingertip, link_state[4][:2], atol=1e-6)
    # Same reach (0.21) for both arms.
    assert np.linalg.norm(fingertip_position(np.zeros(n_joints), n_joints)) == pytest.approx(REACH)


def test_targets_one_per_quadrant_within_reach(make_env):
    env = make_env()
    for seed in range(20):
        env.reset(seed=seed)
        positions = env.target_positions
        radii = np.linalg.norm(positions, axis=1)
        assert np.all(radii >= TARGET_MIN_RADIUS - 1e-9) and np.all(radii <= REACH + 1e-9)
        angles = np.sort(np.arctan2(positions[:, 1], positions[:, 0]) % (2 * math.pi))
        gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * math.pi]))
        assert np.all(gaps >= math.pi / 3 - 1e-9)  # 30° windows, one per 90° side


def test_observation_layout(make_env):
    env = make_env(goal_sequence=(1, 3))
    obs, info = env.reset(seed=2)
    goal = env.target_positions[1]
    angles, velocities = env._angles, env._velocities
    np.testing.assert_allclose(obs[:2], goal, atol=1e-6)
    np.testing.assert_allclose(obs[2:4], env.fingertip - goal, atol=1e-6)
    np.testing.assert_allclose(obs[4:], [math.cos(angles[0]), math.sin(angles[0]), velocities[0], angles[1], velocities[1]], atol=1e-6)
    assert info == {"subtask": 0, "target": 1, "subtask_completed": False, "is_success": False,
                    "distance": pytest.approx(np.linalg.norm(obs[2:4]), abs=1e-6)}
    assert env.get_state().shape == (env.state_dim,) == (2 + 2 + 2 + 8,)


def _put_fingertip_on(env, point):
    angles = InverseKinematics(env.n_joints).solve(point, env._angles)
    for joint, angle in zip(env._joints, angles):
        env._client.resetJointState(env._arm, joint, float(angle), 0.0)
    env._read_joints()


def test_completion_rule_counts_frames_inside_the_radius(make_env):
    env = make_env(goal_sequence=(0, 2), completion_window=40, completion_count=36)
    env.reset(seed=4)
    _put_fingertip_on(env, env.target_positions[0])
    for step in range(1, 36):
        _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
        assert not info["subtask_completed"] and info["subtask"] == 0, step
    _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["subtask_completed"] and info["subtask"] == 1 and info["target"] == 2 and not terminated
    _put_fingertip_on(env, env.target_positions[2])
    results = [env.step(np.zeros(2, dtype=np.float32)) for _ in range(36)]
    assert results[-1][2] and results[-1][4]["is_success"]
    assert not any(r[2] for r in results[:-1])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))


def test_reward_is_progress_towards_the_goal(make_env):
    env = make_env()
    _, info = env.reset(seed=5)
    distance = info["distance"]
    action = np.array([0.5, -1.0], dtype=np.float32)
    _, reward, *_, info = env.step(action)
    assert reward == pytest.approx(100 * (distance - info["distance"]) - 0.01 * 1.25, abs=1e-5)


def test_reset_options_colours_goals_and_start_distance(make_env):
    env = make_env()
    red = (1.0, 0.0, 0.0)
    env.reset(seed=0, options={"colors": [red, red, red, red], "goal_sequence": [3]})
    frame = env.render().astype(int)
    reddish = (frame[..., 0] > 150) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
    assert reddish.sum() > 20
    assert env.goal_sequence == (3,)
    for seed in range(30):
        _, info = env.reset(seed=seed, options={"min_start_distance": 0.15})
        assert info["distance"] >= 0.15
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"colour": red})


def test_start_near_target_puts_the_resting_fingertip_in_the_completion_disc(make_env):
    env = make_env()
    elbows = set()
    for seed in range(40):
        env.reset(seed=seed, options={"start_near_target": 2})
        assert np.linalg.norm(env.fingertip - env.target_positions[2]) <= env.completion_radius + 1e-6
        assert np.all(env.get_state()[env.n_joints : 2 * env.n_joints] == 0.0)
        elbows.add(bool(env.get_state()[1] > 0))
    assert elbows == {True, False}  # either IK solution
    with pytest.raises(ValueError, match="start_near_target"):
        env.reset(options={"start_near_target": 7})


def test_render_is_a_64_pixel_rgb_top_down_view(make_env):
    env = make_env(colors=[color_rgb(c) for c in META_TRAIN_COLORS])
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    # The light-grey ground fills the corners; the arm's base is at the centre.
    assert frame[0, 0].min() > 150
    assert not np.array_equal(frame[32, 32], frame[0, 0])


def test_each_target_is_drawn_in_its_colour_at_its_own_position(make_env):
    """Colour k's pixels lie where target k is: one top-down scale maps every target's (x, y) onto
    the centroid of its colour's pixels (x to the right, y up), within 2 pixels."""
    colours = [color_rgb(c) for c in META_TRAIN_COLORS]
    env = make_env(colors=colours)
    world, pixels = [], []
    for seed in range(3):
        env.reset(seed=seed)
        frame = env.render().astype(np.int64)
        centre = (np.array(frame.shape[1::-1]) - 1) / 2
        for k, rgb in enumerate(colours):
            ys, xs = np.nonzero(np.abs(frame - np.asarray(rgb) * 255).max(axis=-1) < 40)
            assert len(xs) > 5, (seed, k)  # the disc shows, in its own colour
            x, y = env.target_positions[k]
            world.append((x, -y))
            pixels.append((xs.mean() - centre[0], ys.mean() - centre[1]))
    world, pixels = np.ravel(world), np.ravel(pixels)
    scale = float(world @ pixels / (world @ world))  # pixels per metre, fitted
    assert scale > 0 and np.abs(pixels - scale * world).max() < 2.0


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="n_joints"):
        MultiReacherEnv(n_joints=4)
    with pytest.raises(ValueError, match="goal_sequence"):
        MultiReacherEnv(goal_sequence=(0, 5))
    with pytest.raises(ValueError, match="colors"):
        MultiReacherEnv(n_targets=2, colors=[(1, 0, 0)])


def test_palette_has_distinct_colours_and_the_reference_splits():
    assert PALETTE.shape == (N_COLORS, 3) and N_COLORS >= 72
    assert len({tuple(np.round(c, 3)) for c in PALETTE}) == N_COLORS
    first_block_hues = {round(colorsys.rgb_to_hsv(*rgb)[0] * 360) for rgb in PALETTE[:18]}
    assert first_block_hues == {h % 360 for h in range(0, 360, 20)}
    assert list(PALETTE[:18].max(axis=1)) == [1.0] * 18  # V = 1
    assert set(META_TRAIN_COLORS).isdisjoint(UNSEEN_COLORS)


def test_set_arm_pose_moves_the_fingertip_and_the_goal_distance(make_env):
    env = make_env(n_joints=2, render_mode="rgb_array")
    env.reset(seed=0)
    before = env.render()
    env.set_arm_pose([0.5, -1.0])
    assert np.allclose(env.fingertip, fingertip_position(np.array([0.5, -1.0]), 2))
    goal = env.get_state()[6 + 2 * env.current_target: 8 + 2 * env.current_target]
    assert env.goal_distance == pytest.approx(float(np.linalg.norm(env.fingertip - goal)), abs=1e-6)
    assert not np.array_equal(env.render(), before)


@pytest.mark.parametrize("n_joints", [2, 3])
def test_another_env_renders_a_scene_to_the_same_pixels(make_env, n_joints):
    env = make_env(n_targets=3, n_joints=n_joints, goal_sequence=(0,))
    renderer = make_env(**env.scene_renderer().keywords)  # a picklable partial: what a worker process gets
    assert env.scene_renderer().func is MultiReacherEnv
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    differing = 0
    for step in range(60):
        if step == 30:  # another episode, other targets' colours: the renderer repaints them
            env.reset(seed=1, options={"colors": [color_rgb(c) for c in (3, 4, 5)]})
        frame = env.render()
        np.testing.assert_array_equal(renderer.render_scene(env.scene()), frame)
        env.step(rng.uniform(-1, 1, n_joints))
        differing += not np.array_equal(env.render(), frame)
    assert differing > 50  # the scenes moved
    assert env.scene().nbytes < 200 < env.render().nbytes
    with pytest.raises(ValueError, match=r"render_scene: expected a scene .* shape \(%d,\)" % (n_joints + 15)):
        renderer.render_scene(env.scene()[:-1])
