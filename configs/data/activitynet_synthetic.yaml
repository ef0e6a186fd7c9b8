# A small synthetic pair in exactly the official ActivityNet layout (class-structured features),
# written once into ${paths.data_dir}/activitynet_synthetic and read like the real files.
# NOT the real dataset: for tests, the demo and CI.
defaults:
  - activitynet

synthetic_dir: ${paths.data_dir}/activitynet_synthetic
synthetic_spec:
  n_classes: 25
  train_videos_per_class: 8
  val_videos_per_class: 3
  n_testing_videos: 4
  n_missing_videos: 2
  seed: 0
val_episodes: 20
test_episodes: 20
train_episodes_per_epoch: 200
# short sequences keep a CPU run quick (5 segments of <= 24 vectors per video)
max_segment_len: 24
