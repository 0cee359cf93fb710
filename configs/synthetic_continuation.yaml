# Stage 3 of the embedded default model (scripts/train_default_weights.sh, RECIPE=photos):
# stage 1's trainables (encoder blocks 0-3, head, decoder, damping) continue on the procedural
# world, from the float16 export of stages 1-2 (outputs/photos/dran_photos_stages12.ckpt),
# 1000 steps at a third of stage 1's learning rate.
#   dran fit --config configs/synthetic_continuation.yaml \
#     --model.init_args.init_from outputs/photos/dran_photos_stages12.ckpt
# Why: stage 1 on the photo-textured world with camera effects gives the accuracy on real
# photographs, but loses recall on procedural streets it never rendered, most at night and with
# wide baselines (benchmarks/bench_suite.py). 1000 procedural steps from there brought every
# street condition of the suite above both the photo-trained and the procedural-only models at
# (0.25 m, 2 deg) and kept the real sets' accuracy (docs/training.md §3). conv5 and GeM (stage 2)
# stay frozen: the regional retrieval descriptor comes from the hypercolumn, which this stage
# trains. Everything else as stage 1 (configs/synthetic_localization.yaml).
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
    init_args: {save_dir: outputs/training, name: synthetic_continuation}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {dirpath: outputs/training/synthetic_continuation/checkpoints, save_last: true, save_top_k: 0, every_n_train_steps: 50, enable_version_counter: false}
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
    lr: 1.0e-4
    damping_lr_scale: 100.0
    trainable: ^extractor\.(encoder\.[0-3]|head|decoder|adaptation|uncertainty)\.|^optimizer\.
    match_weight: 1.0
    match_temperature: 0.05
    init_from: outputs/photos/dran_photos_stages12.ckpt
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
