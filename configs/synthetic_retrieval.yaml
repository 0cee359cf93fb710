# Stage 1 of the embedded default model: retrieval training of the width-0.25 encoder + GeM on
# the procedural world (CPU, minutes). Run by scripts/train_default_weights.sh, or:
#   dran fit --config configs/synthetic_retrieval.yaml
# There are no ImageNet weights here, so the encoder starts from PyTorch's random init and the
# learning rate is that of training from scratch (1e-4), not cirtorch's fine-tuning 1e-6.
seed_everything: 0
trainer:
  accelerator: cpu
  max_steps: 600
  val_check_interval: 200
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value
  enable_progress_bar: false
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args: {save_dir: outputs/training, name: synthetic_retrieval}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {dirpath: outputs/training/synthetic_retrieval/checkpoints, save_last: true, save_top_k: 0}
model:
  class_path: dran_lightning.lit.DRANRetrievalModule
  init_args:
    width: 0.25
    head_init: conv5       # the paper's localization head: a copy of conv5 (follows it here)
    num_iters: 15
    pad: 2
    lr: 1.0e-4
    pool_lr_scale: 10.0
    weight_decay: 1.0e-6
    margin: 0.7
    num_negatives: 5
data:
  class_path: datamodules.SyntheticRetrievalDataModule
  init_args:
    batch_size: 4
    image_size: [160, 120]
    num_negatives: 5
    train_tuples: 2400
    val_tuples: 96
    augment: true
    seed: 0
