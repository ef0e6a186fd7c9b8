# ActivityNet v1.3 C3D features as one-shot pseudo-tasks (paper §V, panel D; REFERENCE §3, §5).
# The two official files cannot be fetched by lfo: download them, then either
#   python train.py model=reptile_gru data=activitynet \
#     data.features_path=/path/to/sub_activitynet_v1-3.c3d.hdf5 \
#     data.annotations_path=/path/to/activity_net.v1-3.min.json
# or export LFO_ACTIVITYNET_FEATURES / LFO_ACTIVITYNET_ANNOTATIONS (used when these are null).
_target_: lfo.data.activitynet_datamodule.ActivityNetDataModule
features_path: null
annotations_path: null
# data=activitynet_synthetic sets these: a small pair in the official layout, written once
synthetic_dir: null
synthetic_spec: null
n_way: 5
# 1: every C3D vector (16-frame clips every 8 frames); 2: every other one ("every 16 frames")
feature_stride: 1
# crop segments longer than this many vectors to a random window (null: whole segments)
max_segment_len: null
# deterministic class split, written to ${paths.output_dir}/class_split.json
meta_train_fraction: 0.8
split_seed: 0
# keep only this many classes before splitting (e.g. 100, the paper's count); null: all 200
n_classes: null
# episodes (meta-learning) | snippets (classifier baseline: labelled sequences, global class ids)
train_sampling: episodes
batch_size: 4
train_episodes_per_epoch: 1000
segments_per_sequence: 5
val_episodes: 100
test_episodes: 100
eval_repeats: 3
eval_seed: 1234
# videos of the held-out classes are unseen whatever their subset
test_subsets: [training, validation]
# also test the validation episodes (seen classes, new videos) -> test/miou_validation
test_on_validation: true
num_workers: 0
seed: ${seed}
output_dir: ${paths.output_dir}
