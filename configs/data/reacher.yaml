# Reacher videos of a paper preset (REFERENCE §2), generated once into ${paths.data_dir}, as
# one-shot localization episodes (lfo/data/reacher_datamodule.py).
_target_: lfo.data.reacher_datamodule.ReacherDataModule
data_dir: ${paths.data_dir}
# a (4 colours, 2-step tasks), b (6 colours, 3-step, 1 distractor), c (36 colours, 2-step)
preset: a
# null: the preset's own count (a: 100, b: 40, c: 3)
videos_per_task: null
seed: ${seed}
# the seed of the held-out and validation split (null: data.seed); name a run's seed here to keep its
# split under another seed, e.g. MAML seeds from one classifier (model.init_from warns where they differ)
split_seed: null
# episodes (meta-learning) | snippets (classifier baseline; model=classifier sets it)
train_sampling: episodes
meta_batch_size: 4
episodes_per_epoch: 1000
snippet_batch_size: 32
eval_batch_size: 4
# snippets: 16 frames every 8; windows that mix labels are dropped (else: middle frame's label)
snippet_length: 16
snippet_stride: 8
drop_mixed_windows: true
# per meta-train task: this share of its videos held out for the same_task test, >= this many
# (tasks too small to keep 2 for training: see lfo/data/reacher_datamodule.py)
heldout_fraction: 0.2
min_heldout_per_task: 2
# test protocol: all ordered pairs of held-out videos, at most max_pairs_per_task per task, repeated
eval_repeats: 3
max_pairs_per_task: 100
# validation: this many more videos per task, taken from training (never a test video; 0: the
# held-out videos, as the original), a cheaper draw of pairs
val_videos_per_task: 4
val_repeats: 1
val_max_pairs_per_task: 20
num_workers: 0
# any key of a reacher_videos preset (e.g. {n_tasks: 3, unseen_videos_per_task: 10})
dataset_overrides: {}
# training only: random rotations/mirrors of the top-down view (labels unchanged), against
# memorising target layouts (docs/diagnosis_localization.md)
augment: false
# meta-training only (beyond the paper): each episode's colours turned about the grey axis by one
# random angle, demo and target alike, so that training sees target colours beyond its own. This
# covers the unseen-task colours too: report it as what it is, not as generalisation
hue_augment: false
# meta-training only (beyond the paper): each episode's colour channels in one random order of the
# 6, demo and target alike; saturated colours stay saturated (a hue rotation dims them), and the
# training colours' distances stay as they are. Like hue_augment, it reaches unseen colours
channel_permute: false
# beyond the paper: each episode's (meta-training) or snippet's (classifier) colours times a random
# matrix near the identity (gains from U(1 - s, 1), each channel taking up to s/2 of the others);
# s in [0, 1), 0: off. Panel A's four training colours have red = 1 - blue and no middle channel
# value but green's .67; mixing shows the features colours off that plane. Small s (0.2) keeps
# the classifier's colour labels apart; at 0.5 yellow can come near the unseen 80° (docs/results.md)
color_mix: 0.0
# meta-training only (beyond the paper): this fraction of the episodes (0: none) has each target
# colour repainted with a hue of its own, demo and target alike, and both videos rendered again
# from their stored states. Hues lie 20° or more apart and more than 10° from every colour of the
# test splits and of unseen_val_colors, so those stay unseen. Unlike the transforms above, it shows
# training pairs of close hues (lfo/data/target_recoloring.py)
recolor_targets: 0.0
# of those recoloured episodes, this fraction (0: none) draws the demo's first two goal colours 20-30°
# apart; panel A's hardest tasks are its 20° goal pairs (seen 40°/60°, unseen 80°/100°), and a
# uniform draw puts the goal pair under 30° apart in only 5-6% of the episodes
recolor_close_goals: 0.0
# of those recoloured episodes' colours (beyond the paper), the lowest saturation factor: each drawn
# colour's saturation is its own times U(this, 1) (1: off). Full hues outside the held-out windows
# never show panel A's red at a middle level where green is 1, which is all that tells its unseen
# 80° from 100°; paler colours do. Drawn colours keep 1/6 (the 10° margin) from every held-out colour
# and each other in RGB too. Seed 2, 800 iterations, s = 0.5: 80° / 100° stayed at chance (0.34 against
# 0.33) and the unseen row fell 0.711 -> 0.691 (docs/results.md, twenty-seventh session)
recolor_min_saturation: 1.0
# "none of the above" test set (last test set, none_of_the_above): each held-out demo paired with a
# video of another task that reaches one colour the demo shows but never reaches (its distractor);
# those target snippets are labelled -1. null: on for preset b only. At most this many pairs per
# demo task and repeat (eval_repeats); the validation videos give the same kind of episodes for
# choosing model.none_threshold=auto
none_test: null
none_max_pairs_per_task: 25
# beyond the paper: a second validation set (metrics val_unseen/*) of tasks over colours that no
# split of the preset uses, in a file of its own: how a setting does on colours it never trained
# on, without a test video (a: [8, 9, 10, 11]; b: [12, ..., 17]; c uses all 72 colours). For
# reading: checkpoints and the model's "auto" settings are still chosen on val alone. null: off
unseen_val_colors: null
unseen_val_videos_per_task: 10
