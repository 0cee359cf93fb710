# Stage 1 of the embedded default model (scripts/train_default_weights.sh): localization training
# of the width-0.25 network on the procedural world (CPU, under 15 minutes).
#   dran fit --config configs/synthetic_localization.yaml
#
# Why the stage order and freezing differ from the paper: the paper's frozen encoder comes from
# ImageNet + SfM-120k retrieval training; here there are no pretrained weights, so the encoder's
# blocks 0-3 (the sparse-to-dense matching features) are trained in this stage, by the auxiliary
# dense hypercolumn matching loss (match_weight) and the LM loss through the decoder skips. Only
# conv5 (encoder.4) and GeM, the retrieval branch, stay frozen; they are trained afterwards on
# top of these frozen blocks (configs/synthetic_retrieval.yaml), which keeps DRAN's principle of
# one shared frozen feature hierarchy. The head starts random (the released code's choice).
# Smaller than the paper's set-up for the CPU: 160x120 renders, 256 points, 5 LM iterations per
# level (the unrolled LM's many small operations dominate a step: 5 instead of 10 iterations
# make it 20 % faster at the same validation error). Night is drawn 3 times as often as each
# other query condition: it is the hardest one.
seed_everything: 0
trainer:
  accelerator: cpu
  max_steps: 1000
  val_check_interval: 500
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
      init_args: {dirpath: outputs/training/synthetic_localization/checkpoints, save_last: true, save_top_k: 0, every_n_train_steps: 50, enable_version_counter: false}
    - class_path: dran_lightning.callbacks.LocalizationImageLogger
      init_args: {every_n_steps: 300, num_val_batches: 1}
model:
  class_path: dran_lightning.lit.DRANLocalizationModule
  init_args:
    network:  # DRANConfig: the network and its per-level LM
      width: 0.25
      head_init: random
      num_iters: 5
      pad: 2
    lr: 3.0e-4
    damping_lr_scale: 100.0
    trainable: ^extractor\.(encoder\.[0-3]|head|decoder|adaptation|uncertainty)\.|^optimizer\.
    match_weight: 1.0
    match_temperature: 0.05
data:
  class_path: dran_lightning.datamodules.SyntheticPairsDataModule
  init_args:
    batch_size: 2
    num_workers: 1
    image_size: [160, 120]
    conditions: [day, overcast, dusk, night, night, night, winter, autumn]
    max_num_points3D: 256
    train_pairs: 1800
    val_pairs: 32
    augment: false
    seed: 0
