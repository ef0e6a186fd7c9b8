# @package _global_
# The classifier baseline of Table I (REFERENCE §3): the paper's 3D CNN trained as a plain
# classifier over all meta-train colours, then localization by nearest demo snippet (Euclidean,
# 256-d features). `python train.py model=classifier data=reacher`.
model:
  _target_: lfo.models.classifier_module.ClassifierLocalizer
  net:
    name: cnn3d
    # batch (the original: each video normalised by its own snippets) | running | group | instance
    norm: batch
    # output channels of the three conv blocks (the original: [8, 16, 16]; beyond it, wider first
    # blocks, lfo/models/components/cnn3d.py); a MAML run from init_from needs the classifier's
    channels: [8, 16, 16]
    # null: the number of meta-train classes, read from the datamodule (n_train_classes)
    n_way: null
  lr: 1.0e-4
  # L2 coefficient (Adam's coupled weight decay = the original's 0.01 * l2_loss)
  weight_decay: 0.01
  # fine-tune from a checkpoint (weights only, head excluded); resuming is ckpt_path=
  init_from: null

# the classifier trains on batches of single snippets with global colour labels
data:
  train_sampling: snippets
