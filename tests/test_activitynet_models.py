"""The GRU network, the ActivityNet model configs on the real Lightning path, and the end-to-end
``python train.py model=reptile_gru data=activitynet`` on a written fixture."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate

from lfo.data.activitynet import ANNOTATIONS_ENV, FEATURES_ENV, ActivityNetDataError
from lfo.data.activitynet_datamodule import ActivityNetDataModule
from lfo.data.activitynet_synthetic import SyntheticSpec, write_synthetic_activitynet
from lfo.errors import LfoInputError
from lfo.models.components.gru import GRUNet
from lfo.models.components.registry import build_net

ROOT = Path(__file__).resolve().parents[1]
# 25 classes -> 20 meta-train, 5 meta-test; short videos
SMALL_SPEC = {"n_classes": 25, "train_videos_per_class": 3, "val_videos_per_class": 2, "max_duration_s": 16.0}




# -- the network ---------------------------------------------------------------------------------
def test_gru_net_maps_one_video_to_logits_in_time_order():
    net = build_net({"name": "gru", "input_dim": 500, "n_way": 5, "fc_dim": 32, "hidden_dim": 24})
    assert isinstance(net, GRUNet) and isinstance(net.head, torch.nn.Linear)
    x = torch.randn(17, 500)
    assert net(x).shape == (17, 5) and net.features(x).shape == (17, 24)
    # unidirectional: the first outputs do not depend on later snippets
    changed = x.clone()
    changed[10:] += 1.0
    torch.testing.assert_close(net(x)[:10], net(changed)[:10])
    assert not torch.allclose(net(x)[10:], net(changed)[10:])
    # a batch of equal-length videos gives the same as each video alone
    torch.testing.assert_close(net(torch.stack([x, changed]))[1], net(changed))
    with pytest.raises(ValueError, match=r"expected \(N, 500\)"):
        net(torch.randn(4, 499))


def test_bidirectional_gru_doubles_the_features():
    net = GRUNet(n_way=3, fc_dim=16, hidden_dim=8, bidirectional=True)
    assert net.features(torch.randn(6, 500)).shape == (6, 16) and net(torch.randn(6, 500)).shape == (6, 3)


@pytest.mark.parametrize("use_cudnn", [True, False])
def test_second_order_gradients_flow_through_the_gru(use_cudnn):
    # CPU: both settings; on cuDNN only use_cudnn=False is twice differentiable (maml_gru.yaml)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and use_cudnn:
        pytest.skip("cuDNN's GRU has no double backward")
    torch.manual_seed(0)
    net = GRUNet(n_way=3, fc_dim=16, hidden_dim=8, use_cudnn=use_cudnn).to(device)
    x, y = torch.randn(9, 500, device=device), torch.randint(0, 3, (9,), device=device)
    params = list(net.parameters())
    grads = torch.autograd.grad(torch.nn.functional.cross_entropy(net(x), y), params, create_graph=True)
    second = torch.autograd.grad(sum((g**2).sum() for g in grads), params)
    assert all(torch.isfinite(g).all() for g in second)
    assert any(g.abs().sum() > 0 for g in second)


@pytest.mark.parametrize("use_cudnn", [True, False])
def test_the_gru_runs_without_cudnn_exactly_when_asked(use_cudnn):
    # checkable on a CPU too: what cuDNN's switch says while the GRU itself runs
    net = GRUNet(n_way=3, fc_dim=16, hidden_dim=8, use_cudnn=use_cudnn)
    seen = []
    net.backbone.gru.register_forward_pre_hook(lambda module, args: seen.append(torch.backends.cudnn.enabled))
    with torch.backends.cudnn.flags(enabled=True):
        net(torch.randn(4, 500))
        assert torch.backends.cudnn.enabled  # restored after the forward
    assert seen == [use_cudnn]


# -- configs on the real Lightning path -----------------------------------------------------------
def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="train", overrides=overrides, return_hydra_config=True)


@pytest.fixture(scope="module")
def fixture_pair(tmp_path_factory):
    return write_synthetic_activitynet(tmp_path_factory.mktemp("anet"), SyntheticSpec(**SMALL_SPEC))


@pytest.mark.parametrize("model", ["reptile_gru", "rnn_classifier", "maml_gru"])
def test_each_activitynet_model_trains_and_tests_through_lightning(model, fixture_pair, tmp_path):
    features, annotations = fixture_pair
    cfg = _compose(
        [
            f"model={model}",
            "data=activitynet",
            f"data.features_path={features}",
            f"data.annotations_path={annotations}",
            f"data.output_dir={tmp_path}",
            "data.max_segment_len=8",
            "data.val_episodes=2",
            "data.test_episodes=2",
            "data.eval_repeats=2",
            "model.net.fc_dim=16",
            "model.net.hidden_dim=16",
        ]
        + ([] if model == "rnn_classifier" else ["model.inner_steps=1", "model.eval_inner_steps=1"])
    )
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    trainer = L.Trainer(
        max_epochs=1, limit_train_batches=2, limit_val_batches=1, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, inference_mode=False, default_root_dir=tmp_path,
    )
    trainer.fit(module, datamodule=datamodule)
    metrics = dict(trainer.callback_metrics)  # test() starts its own metrics
    trainer.test(module, datamodule=datamodule)
    metrics.update(trainer.callback_metrics)
    for key in ("val/miou", "val/acc", "test/miou", "test/acc", "test/miou_validation", "test/acc_validation"):
        assert key in metrics and 0.0 <= float(metrics[key]) <= 1.0, key
    split = json.loads((tmp_path / "class_split.json").read_text())
    assert len(split["meta_train"]) == 20 and len(split["meta_test"]) == 5
    assert datamodule.test_set_names == ["", "validation"]


def test_the_classifier_batches_are_one_sequence_with_global_ids(fixture_pair, tmp_path):
    datamodule = ActivityNetDataModule(*fixture_pair, train_sampling="snippets", segments_per_sequence=4)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    assert batch["x"].dim() == 2 and batch["x"].shape[1] == 500 and batch["y"].shape == batch["x"].shape[:1]
    assert 0 <= int(batch["y"].min()) and int(batch["y"].max()) < datamodule.n_train_classes == 20


def test_episode_batches_follow_the_contract(fixture_pair):
    datamodule = ActivityNetDataModule(*fixture_pair, batch_size=3)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    assert batch["support_x"].shape[0] == 3 and batch["support_x"].shape[2] == 500
    assert batch["support_mask"].shape == batch["support_y"].shape and batch["n_way"] == 5
    real = batch["support_y"][batch["support_mask"]]
    assert int(real.min()) == 0 and int(real.max()) == 4
    assert batch["repeat"].tolist() == [0, 0, 0]


def test_workers_read_with_their_own_handle_and_give_the_same_episodes(fixture_pair):
    loaders = []
    for workers in (0, 2):
        datamodule = ActivityNetDataModule(*fixture_pair, train_episodes_per_epoch=8, num_workers=workers)
        datamodule.setup("fit")
        datamodule.features.read(datamodule.features.segments[0])  # a handle open before the fork
        loaders.append([batch["support_x"] for batch in datamodule.train_dataloader()])
    assert len(loaders[0]) == len(loaders[1]) == 2
    assert all(torch.equal(a, b) for a, b in zip(*loaders))


@pytest.mark.parametrize(("setting", "value", "expected"), [
    ("test_subsets", "validation", r"data.test_subsets: expected a non-empty list of \('training', 'validation'\)"),
    ("test_subsets", ["testing"], "data.test_subsets"),
    ("test_subsets", None, "data.test_subsets: expected a non-empty list"),
    ("max_segment_len", 0, r"data.max_segment_len: expected null \(whole segments\) or an integer >= 1, got 0"),
    # -3 would keep all but 3 classes, 0 all of them
    ("n_classes", -3, r"data.n_classes: expected null \(every class\) or an integer >= 2, got -3"),
    ("n_classes", 0, r"data.n_classes: expected null \(every class\) or an integer >= 2, got 0"),
    ("train_sampling", "snippet", r"data.train_sampling: expected one of"),
])
def test_bad_settings_are_refused_before_any_work(setting, value, expected):
    with pytest.raises(LfoInputError, match=expected):
        ActivityNetDataModule(**{setting: value})


def test_a_missing_file_is_a_clear_data_error(tmp_path, monkeypatch):
    monkeypatch.delenv(FEATURES_ENV, raising=False)
    monkeypatch.delenv(ANNOTATIONS_ENV, raising=False)
    datamodule = ActivityNetDataModule(features_path=str(tmp_path / "missing.hdf5"), annotations_path=None)
    with pytest.raises(ActivityNetDataError, match="missing.hdf5"):
        datamodule.setup("fit")


# -- the command of the issue ---------------------------------------------------------------------
@pytest.mark.skipif(not (ROOT / "train.py").exists(), reason="train.py not there yet")
def test_train_py_reptile_gru_on_activitynet_writes_the_test_metrics(fixture_pair, tmp_path):
    features, annotations = fixture_pair
    env = {
        **os.environ, "OMP_NUM_THREADS": "1", "LFO_ROOT": str(tmp_path),
        FEATURES_ENV: str(features), ANNOTATIONS_ENV: str(annotations),
    }
    # exactly `python train.py model=reptile_gru data=activitynet`, plus a tiny budget
    command = [
        sys.executable, "train.py", "model=reptile_gru", "data=activitynet",
        "debug=fast", "logger=none", "data.max_segment_len=8", "data.val_episodes=2", "data.test_episodes=2",
        "data.eval_repeats=1", "model.net.fc_dim=16", "model.net.hidden_dim=16", "model.inner_steps=1",
        "model.eval_inner_steps=1",
    ]
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (metrics_path,) = (tmp_path / "logs").rglob("metrics.json")
    metrics = json.loads(metrics_path.read_text())
    assert 0.0 <= metrics["test/miou"] <= 1.0 and 0.0 <= metrics["test/acc"] <= 1.0
    assert (metrics_path.parent / "class_split.json").is_file()


def test_train_py_prints_a_setting_refused_by_the_datamodule_as_a_plain_error(fixture_pair, tmp_path):
    features, annotations = fixture_pair
    env = {**os.environ, "OMP_NUM_THREADS": "1", "LFO_ROOT": str(tmp_path),
           FEATURES_ENV: str(features), ANNOTATIONS_ENV: str(annotations)}
    command = [sys.executable, "train.py", "model=reptile_gru", "data=activitynet", "logger=none",
               "data.max_segment_len=0"]
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    assert "error: data.max_segment_len: expected null (whole segments) or an integer >= 1, got 0" in result.stderr
    assert "Traceback" not in result.stderr and "InstantiationException" not in result.stderr
