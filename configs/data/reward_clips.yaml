# Frame pairs from one task's clips, for model=reward_pairwise (lfo/data/reward_datamodule.py).
_target_: lfo.data.reward_datamodule.RewardClipDataModule
data_dir: ${paths.data_dir}
# the video store to generate/reuse (any lfo.data.reacher_videos preset key): new videos (seed 1)
# of preset A's tasks, so a localizer trained on preset A (seed 0) never saw them
dataset:
  preset: A
  seed: 1
  unseen_videos_per_task: 0
split: train
# colour ids of the task (the paper's {orange, green}); null: the split's first task
task: [0, 1]
n_subtasks: 2
# the one-shot demo among the task's videos: its goal order defines subtask 0, 1, ...
demo_index: 0
# use only the first N videos of the task (null: all)
max_videos: null
# gt | localizer | single_demo | unsegmented
clip_source: gt
# clip_source=localizer: a MetaLocalizer checkpoint trained for n_subtasks steps, or a classifier
# checkpoint (model=classifier: each target snippet takes the label of the nearest demo snippet)
localizer_ckpt: null
# how the localizer's snippet probabilities become labels: argmax (per snippet, the paper) | model
# (the checkpoint's own temporal decoding) | viterbi | median | segments (beyond the paper: each
# subtask exactly one contiguous run, in the best order)
localizer_decoding: argmax
# beyond the paper: clips only from this share of the localized videos, those the localizer is
# most confident about (mean log-probability of its labels); the demo's segments always stay
localizer_keep_fraction: 1.0
# beyond the paper: frames cut off the end of each localized clip that ends at a predicted boundary
# (not at the video's end): localizers end a step late, while the arm lingers at its goal
localizer_boundary_trim: 0
# beyond the paper: each clip end and start at a predicted boundary first moves to where the arm
# sets off again (frame motion), within this many frames (0: off); the trim then applies
localizer_boundary_snap: 0
# clips of <= 32 frames are dropped (REFERENCE §4)
min_clip_length: 33
# fewer usable clips than this for any subtask is an error before training
min_clips: 1
# share of the task's videos held out (by video; the demo always trains)
val_fraction: 0.2
train_pairs_per_epoch: 3200
val_pairs: 640
batch_size: 32
# beyond the paper: the same random rotation/mirror of the top-down view for both frames of a
# training pair (validation pairs stay as they are)
augment: false
# beyond the paper: N frames of the task's scene at random arm poses (the robot's own env, no demo)
# and the share of training pairs that put one of them before a frame of a clip's last 10%
off_demo_frames: 0
off_demo_fraction: 0.25
# beyond the paper: the share of the (non-off-demo) training pairs at most near_pair_gap frames
# apart (the scale of PPO's steps; the paper's pairs are any two frames of a clip)
near_pair_fraction: 0.0
near_pair_gap: 8
num_workers: 0
seed: ${seed}
