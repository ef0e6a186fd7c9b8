"""Target recolouring of meta-training episodes (data.recolor_targets) on a tiny generated preset A:
real pybullet videos, rendered again from their stored states."""

import colorsys

import numpy as np
import pytest
import torch

from lfo.data.episodes import SnippetVideo
from lfo.data.reacher_datamodule import ReacherDataModule
from lfo.data.target_recoloring import TargetRecoloring, VideoScene
from lfo.envs.colors import color_hue, color_rgb
from lfo.envs.reacher import GROUND_RGB
from test_reacher_datamodule import data_dir, tiny  # noqa: F401  (its tiny dataset and fixture)

HELD_OUT = [4, 5, 6, 7, 8, 9, 10, 11]  # preset A's unseen colours and the validation set's


def _hue_gap(a, b):
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def _target_hues(frames: np.ndarray) -> list[float]:
    """The hues of a frame stack's lit, saturated pixels, clustered (gaps over 5°), without the
    fingertip's 165°, which no recolouring touches: the targets' hues. The ground, the border and
    the arm are too grey or too dark."""
    pixels = np.unique(frames.reshape(-1, 3), axis=0).astype(float) / 255.0
    lit = (pixels.max(1) >= 0.8) & (pixels.max(1) - pixels.min(1) >= 0.6)
    hues = np.sort([360.0 * colorsys.rgb_to_hsv(*p)[0] for p in pixels[lit]])
    clusters = np.split(hues, np.flatnonzero(np.diff(hues) > 5.0) + 1)
    centres = [float(np.median(c)) for c in clusters if len(c)]
    return [h for h in centres if _hue_gap(h, 165.0) > 3.0]


def test_stored_videos_render_again_from_their_states(data_dir):
    dm = tiny(data_dir, recolor_targets=1.0)
    store = dm._open_store()
    video = store.load("train")[0]
    scene = VideoScene.from_states(video.states, video.colors, n_joints=2)
    recoloring = dm.target_recoloring()
    same = recoloring.render(scene, {int(c): color_rgb(c) for c in video.colors})
    assert same.shape == video.frames.shape and same.dtype == np.uint8
    # float32 angles move a pixel now and then, no more
    differing = (same != video.frames).any(-1).sum(axis=(1, 2))
    assert differing.max() <= 4 and differing.mean() < 0.5
    new = recoloring.new_colors(np.random.default_rng(0), video.colors)
    repainted = recoloring.render(scene, new)
    moved = (repainted != same).any(-1)
    # only the targets' pixels change, to their new colours: never the ground or the arm
    assert moved.any()
    def hues(pixels):  # of the clearly coloured pixels (edges blend with the ground)
        pixels = pixels.astype(float) / 255.0
        coloured = pixels[(pixels.max(1) >= 0.5) & (pixels.max(1) - pixels.min(1) >= 0.4)]
        return np.array([360.0 * colorsys.rgb_to_hsv(*p)[0] for p in coloured])

    def near(found, wanted):
        return all(min(_hue_gap(h, w) for w in wanted) < 3.0 for h in found)

    before, after = hues(same[moved]), hues(repainted[moved])
    assert len(before) and len(after)
    assert near(before, [color_hue(c) for c in video.colors])  # the targets in their stored colours ...
    assert near(after, [360.0 * colorsys.rgb_to_hsv(*rgb)[0] for rgb in new.values()])  # ... then in the new ones
    assert not (same[moved] == np.array(GROUND_RGB, np.uint8)).all(-1).any()
    assert not (repainted[moved] == np.array(GROUND_RGB, np.uint8)).all(-1).any()
    with pytest.raises(ValueError, match=r"expected \(T, 14\)"):
        VideoScene.from_states(video.states[:, :10], video.colors, n_joints=2)


def test_drawn_hues_avoid_the_held_out_colours_and_each_other():
    scenes = [VideoScene(np.zeros((3, 2)), np.zeros((4, 2)), (0, 1, 2, 3))]
    recoloring = TargetRecoloring(scenes, HELD_OUT, 1.0, {"n_targets": 4, "n_joints": 2, "image_size": 64}, max_colors=8)
    held = [color_hue(c) for c in HELD_OUT]
    assert sorted(round(h) for h in held) == [0, 80, 100, 140, 220, 260, 280, 320]
    assert recoloring.allowed_fraction == pytest.approx(200 / 360, abs=0.01)
    rng = np.random.default_rng(0)
    drawn = []
    for _ in range(300):
        hues = recoloring.draw_hues(rng, 4)
        assert all(_hue_gap(a, b) >= 20.0 for i, a in enumerate(hues) for b in hues[i + 1:])
        drawn.extend(hues)
    assert min(_hue_gap(h, g) for h in drawn for g in held) > 10.0
    # the allowed windows are covered, and close pairs (under 30° apart) are drawn
    assert np.histogram(drawn, bins=36, range=(0, 360))[0].astype(bool).sum() >= 18
    draws = np.reshape(drawn, (300, 4))
    assert any(_hue_gap(a, b) < 30.0 for hues in draws for i, a in enumerate(hues) for b in hues[i + 1:])
    # saturation and value stay; pastel colours stay pastel
    pastel = recoloring.new_colors(rng, [40])[40]
    assert colorsys.rgb_to_hsv(*pastel)[1:] == pytest.approx(colorsys.rgb_to_hsv(*color_rgb(40))[1:])
    # held-out colours that leave too little room fail at once, naming them
    with pytest.raises(ValueError, match="held-out hues"):
        TargetRecoloring(scenes, list(range(18)), 1.0, {"n_targets": 4, "n_joints": 2, "image_size": 64}, max_colors=8)
    with pytest.raises(ValueError, match="probability"):
        TargetRecoloring(scenes, HELD_OUT, 0.0, {}, max_colors=4)


def test_recoloured_episodes_share_new_colours_and_keep_their_labels(data_dir):
    dm = tiny(data_dir, recolor_targets=1.0, augment=False)
    plain = tiny(data_dir, augment=False)
    dataset, plain_dataset = dm.train_dataloader().dataset, plain.train_dataloader().dataset
    training = sorted(color_hue(c) for c in range(4))
    for index in range(3):
        episode, original = dataset[index], plain_dataset[index]
        # the same task, videos, class order and labels: the recolouring draws from a stream of its own
        for key in ("support_y", "query_y", "task_id", "support_video", "query_video"):
            assert torch.equal(torch.as_tensor(episode[key]), torch.as_tensor(original[key])), key
        assert not torch.equal(episode["support_x"], original["support_x"])
        demo = _target_hues(episode["support_x"].permute(0, 2, 3, 4, 1).numpy())
        target = _target_hues(episode["query_x"].permute(0, 2, 3, 4, 1).numpy())
        # demo and target wear the same 4 new colours; the stored videos the training ones
        assert len(demo) == len(target) == 4 and np.allclose(demo, target, atol=2.0)
        assert not np.allclose(demo, training, atol=2.0)
        assert np.allclose(_target_hues(original["support_x"].permute(0, 2, 3, 4, 1).numpy()), training, atol=2.0)
    # off by default, and then the episodes are exactly the stored ones
    assert plain_dataset.recolor is None and dm.train_dataloader().dataset.recolor is not None


def test_recolouring_is_refused_where_it_cannot_keep_the_labels_or_draw_hues(data_dir):
    with pytest.raises(ValueError, match="data.recolor_targets.*train_sampling=episodes"):
        ReacherDataModule(data_dir="unused", preset="a", train_sampling="snippets", recolor_targets=0.5)
    for bad in (-0.1, 1.5, True, "half"):
        with pytest.raises(ValueError, match="data.recolor_targets"):
            ReacherDataModule(data_dir="unused", preset="a", recolor_targets=bad)
    # preset c's unseen colours share every hue with its training ones: refused before any video loads
    with pytest.raises(ValueError, match=r"data.recolor_targets=0.5 with preset 'c'.*held-out hues"):
        ReacherDataModule(data_dir="unused", preset="c", recolor_targets=0.5)


def test_close_goal_hues_put_the_two_goals_20_to_30_degrees_apart(data_dir):
    scenes = [VideoScene(np.zeros((3, 2)), np.zeros((4, 2)), (0, 1, 2, 3))]
    recoloring = TargetRecoloring(scenes, HELD_OUT, 1.0, {"n_targets": 4, "n_joints": 2, "image_size": 64},
                                  max_colors=4, close_goals=1.0)
    held = [color_hue(c) for c in HELD_OUT]
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(200):
        colors = recoloring.new_colors(rng, [0, 1, 2, 3], close_ids=[2, 1])
        hues = {c: 360.0 * colorsys.rgb_to_hsv(*rgb)[0] for c, rgb in colors.items()}
        assert sorted(hues) == [0, 1, 2, 3]
        gaps.append(_hue_gap(hues[1], hues[2]))
        assert all(_hue_gap(hues[a], hues[b]) >= 20.0 - 1e-6 for a in hues for b in hues if a < b)
        assert min(_hue_gap(h, g) for h in hues.values() for g in held) > 10.0
    assert 20.0 - 1e-6 <= min(gaps) and max(gaps) <= 30.0 + 1e-6 and np.std(gaps) > 1.0
    with pytest.raises(ValueError, match="two colour ids"):
        recoloring.new_colors(rng, [0, 1, 2], close_ids=[0])
    with pytest.raises(ValueError, match="data.recolor_close_goals"):
        TargetRecoloring(scenes, HELD_OUT, 1.0, {}, max_colors=4, close_goals=1.5)

    # in the episodes, the close pair is the task's two goals (the demo's labels)
    dm = tiny(data_dir, recolor_targets=1.0, recolor_close_goals=1.0, augment=False)
    dataset = dm.train_dataloader().dataset
    drawn = []
    new_colors = dataset.recolor.new_colors
    dataset.recolor.new_colors = lambda rng, ids, close_ids=(): drawn.append((close_ids, new_colors(rng, ids, close_ids))) or drawn[-1][1]
    for index in range(3):
        episode = dataset[index]
        goals = sorted(dataset.task_classes[int(episode["task_id"])])
        close_ids, colors = drawn[-1]
        assert sorted(close_ids) == goals and len(goals) == 2
        hue = {c: 360.0 * colorsys.rgb_to_hsv(*colors[c])[0] for c in goals}
        assert 20.0 - 1e-6 <= _hue_gap(*hue.values()) <= 30.0 + 1e-6
    for bad in (-0.1, 1.5, True):
        with pytest.raises(ValueError, match="data.recolor_close_goals"):
            ReacherDataModule(data_dir="unused", preset="a", recolor_targets=0.5, recolor_close_goals=bad)
    with pytest.raises(ValueError, match="data.recolor_close_goals.*recolor_targets above 0"):
        ReacherDataModule(data_dir="unused", preset="a", recolor_close_goals=0.5)


def test_close_goals_take_the_demos_first_two_steps_in_their_fraction_and_leave_other_streams_alone():
    scenes = [VideoScene(np.zeros((2, 2)), np.zeros((4, 2)), (0, 1, 2, 3))] * 2
    # a three-goal demo that reaches 2, then 0, then 1 (-1: before its first step)
    demo = SnippetVideo(frames=np.zeros((2, 8, 8, 3), np.uint8), starts=np.zeros(6, int),
                        labels=np.array([-1, 2, 2, 0, 0, 1]), task_id=0)
    env = {"n_targets": 4, "n_joints": 2, "image_size": 64}

    def recorded(close_goals):
        recoloring = TargetRecoloring(scenes, HELD_OUT, 1.0, env, max_colors=4, close_goals=close_goals)
        recoloring.render = lambda scene, colors: demo.frames  # no pybullet needed for the draws
        calls, new_colors = [], recoloring.new_colors

        def recording(rng, ids, close_ids=()):
            calls.append((list(close_ids), new_colors(rng, ids, close_ids)))
            return calls[-1][1]

        recoloring.new_colors = recording
        return recoloring, calls

    recoloring, calls = recorded(0.5)
    for seed in range(400):
        recoloring(np.random.default_rng(seed), [demo, demo], [0, 1])
    close = [c for c, _ in calls if c]
    assert 0.4 < len(close) / len(calls) < 0.6
    assert all(c == [2, 0] for c in close)  # the first two steps, not the two lowest ids
    with pytest.raises(ValueError, match="not among the colours"):
        recoloring.new_colors(np.random.default_rng(0), [0, 1], close_ids=[1, 5])
    # off: the episode's draws are the ones made before close goals existed (one random(), then the hues)
    plain, calls = recorded(0.0)
    for seed in range(20):
        rng = np.random.default_rng(seed)
        rng.random()
        expected = TargetRecoloring(scenes, HELD_OUT, 1.0, env, max_colors=4).new_colors(rng, [0, 1, 2, 3])
        plain(np.random.default_rng(seed), [demo, demo], [0, 1])
        assert calls[-1] == ([], expected)
    # the hue draws themselves are pinned (the values of commit 5483be6, before close goals)
    for close_goals in (0.0, 0.5):
        recoloring, rng = TargetRecoloring(scenes, HELD_OUT, 1.0, env, max_colors=4, close_goals=close_goals), np.random.default_rng(0)
        assert [recoloring.draw_hues(rng, 4).tolist() for _ in range(2)] == [[300.1, 184.6, 121.5, 42.3], [111.5, 17.4, 48.8, 150.8]]
    with pytest.raises(ValueError, match="data.recolor_close_goals.*close_width"):
        TargetRecoloring(scenes, HELD_OUT, 1.0, env, max_colors=4, close_goals=0.5, close_width=0.0)


def test_paler_colours_show_middle_red_at_full_green_and_keep_their_distance_in_rgb():
    scenes = [VideoScene(np.zeros((2, 2)), np.zeros((4, 2)), (0, 1, 2, 3))]
    env = {"n_targets": 4, "n_joints": 2, "image_size": 64}

    def drawn(min_saturation):
        recoloring = TargetRecoloring(scenes, HELD_OUT, 1.0, env, max_colors=4, min_saturation=min_saturation)
        rng = np.random.default_rng(0)
        return recoloring, [list(recoloring.new_colors(rng, [0, 1, 2, 3]).values()) for _ in range(300)]

    def middle_red_at_full_green(episodes):
        return sum(1 for colors in episodes for r, g, _ in colors if g > 0.999 and 0.3 < r < 0.7)

    full, full_episodes = drawn(1.0)
    assert full.margin_rgb == pytest.approx(1 / 6)
    # full hues never show the red levels that tell 80° (.67, 1, 0) from 100° (.33, 1, 0)
    assert middle_red_at_full_green(full_episodes) == 0
    pale, episodes = drawn(0.5)
    assert middle_red_at_full_green(episodes) >= 20
    held = np.array([color_rgb(c) for c in HELD_OUT])
    saturations = []
    for colors in episodes:
        rgb = np.array(colors)
        assert np.linalg.norm(rgb[:, None] - held[None], axis=-1).min() >= 1 / 6 - 1e-9
        apart = np.linalg.norm(rgb[:, None] - rgb[None], axis=-1)[np.triu_indices(len(rgb), 1)]
        assert apart.min() >= 1 / 6 - 1e-9
        saturations.extend(colorsys.rgb_to_hsv(*c)[1] for c in colors)
    # the factor's range, nearly always drawn (a colour keeps its own saturation only when no try keeps the distance)
    assert min(saturations) >= 0.5 - 1e-9 and np.mean(np.array(saturations) < 0.95) > 0.8
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="data.recolor_min_saturation"):
            TargetRecoloring(scenes, HELD_OUT, 1.0, env, max_colors=4, min_saturation=bad)
    # the datamodule passes it on, and refuses it where it would do nothing
    dm = ReacherDataModule(data_dir="unused", preset="a", recolor_targets=0.5, recolor_min_saturation=0.5,
                           unseen_val_colors=[8, 9, 10, 11])
    assert dm._recoloring([], 4).min_saturation == 0.5
    for bad in (0.0, 1.5, True, "pale"):
        with pytest.raises(ValueError, match="data.recolor_min_saturation"):
            ReacherDataModule(data_dir="unused", preset="a", recolor_targets=0.5, recolor_min_saturation=bad)
    with pytest.raises(ValueError, match="data.recolor_min_saturation.*recolor_targets above 0"):
        ReacherDataModule(data_dir="unused", preset="a", recolor_min_saturation=0.5)
