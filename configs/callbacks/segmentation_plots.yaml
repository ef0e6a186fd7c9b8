# Barcode PNGs of a few fixed validation episodes (demo; target ground truth vs prediction) after
# each validation, in ${paths.output_dir}/plots, also logged to wandb when logger=wandb.
# Needs a module with localize(support_x, support_y, query_x) and label(probs) (the localizers have them).
# Use: python train.py "callbacks=[default,segmentation_plots]"
segmentation_plots:
  _target_: lfo.callbacks.segmentation_plots.SegmentationPlots
  dirpath: ${paths.output_dir}/plots
  n_episodes: 4
  every_n_validations: 1
  image_key: val/barcodes
