# Stage 2 of the embedded default model: localization training (head, decoder, adaptation,
# uncertainty, damping through the unrolled LM) from the stage-1 network, on the procedural
# world (CPU, at most 15 minutes). Run by scripts/train_default_weights.sh, or:
#   dran fit --config configs/synthetic_localization.yaml \
#     --model.init_args.init_from outputs/training/synthetic_retrieval/checkpoints/last.ckpt
# Smaller than the paper's set-up for the CPU: width 0.25, 192x144 renders, 256 points, 10 LM
# iterations per level; learning rate 1e-4 (the decoder starts from scratch).
seed_everything: 0
trainer:
  accelerator: cpu
  max_steps: 900
  val_check_interval: 300
  check_val_every_n_epoch: null
  limit_val_batches: 8
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value
  enable_progress_bar: false
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args: {save_dir: outputs/training, name: synthetic_localization}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {dirpath: outputs/training/synthetic_localization/checkpoints, save_last: true, save_top_k: 0}
    - class_path: callbacks.LocalizationImageLogger
      init_args: {every_n_steps: 300, num_val_batches: 1}
model:
  class_path: dran_lightning.lit.DRANLocalizationModule
  init_args:
    width: 0.25
    head_init: conv5
    num_iters: 10
    pad: 2
    lr: 1.0e-4
    damping_lr_scale: 100.0
    init_from: outputs/training/synthetic_retrieval/checkpoints/last.ckpt
data:
  class_path: datamodules.SyntheticPairsDataModule
  init_args:
    batch_size: 2
    image_size: [192, 144]
    max_num_points3D: 256
    train_pairs: 1800
    val_pairs: 32
    augment: true
    seed: 0
