# Fine-tune a trained model on one's own map: any COLMAP model with its images
# (datamodules/colmap.py: pairs of covisible map images, the shared sparse 3D points as
# supervision, as the CMU set-up trains; every 8th image held out for validation).
#   dran fit --config configs/finetune_colmap.yaml \
#     --data.init_args.sfm MAP/sfm --data.init_args.images MAP/images
# then localize with the result:
#   dran localize ... --checkpoint outputs/training/finetune_colmap/checkpoints/last.ckpt
# init_from is the embedded default model (a path relative to the repository root: from
# elsewhere pass --model.init_args.init_from PATH); the network settings must match it.
# What is trained is the paper's localization branch (head, decoder, damping; the hypercolumn
# matching loss trains the head's part of the hypercolumns): the encoder stays frozen. The map
# database is keyed by the weights, so the fine-tuned model builds its own.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 300
  val_check_interval: 100
  check_val_every_n_epoch: null
  limit_val_batches: 8
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value
  enable_progress_bar: true
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args: {save_dir: outputs/training, name: finetune_colmap}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {dirpath: outputs/training/finetune_colmap/checkpoints, save_last: true, save_top_k: 0, enable_version_counter: false}
model:
  class_path: dran_lightning.lit.DRANLocalizationModule
  init_args:
    network:  # DRANConfig: the network and its per-level LM
      width: 0.25
      head_init: random
      num_iters: 5
      pad: 2
    lr: 1.0e-4
    damping_lr_scale: 100.0
    match_weight: 1.0
    match_temperature: 0.05
    init_from: dran_lightning/weights/dran_synthetic.ckpt
data:
  class_path: dran_lightning.datamodules.ColmapPairsDataModule
  init_args:
    sfm: MAP/sfm
    images: MAP/images
    batch_size: 2
    num_workers: 1
    resize: 240            # shorter side, then a random 240x240 crop (the top-left one in validation)
    crop: 240
    max_num_points3D: 256
    min_overlap: 0.2
    init_pose: [0.75, 1.0]
    train_pairs: 600
    val_pairs: 16
    seed: 0
