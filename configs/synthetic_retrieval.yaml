# Stage 2 of the embedded default model (scripts/train_default_weights.sh): retrieval training
# of conv5 (encoder.4) and GeM on top of the frozen blocks 0-3 of stage 1, with the contrastive
# loss and hard negatives mined per batch (CPU, about 10 minutes). Queries are drawn under night
# 3 times as often as under each other condition (as in stage 1); 2000 steps at learning rate
# 3e-4 gave 31 % validation recall@1 where 500 steps at 1e-4 gave 15 %.
#   dran fit --config configs/synthetic_retrieval.yaml \
#     --model.init_args.init_from outputs/training/synthetic_localization/checkpoints/last.ckpt
# The localization branch (head, decoder, damping) is carried along untouched. Learning rate of
# training from scratch (3e-4), not cirtorch's fine-tuning 1e-6: there is no ImageNet start.
seed_everything: 0
trainer:
  accelerator: cpu
  max_steps: 2000
  val_check_interval: 500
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
      init_args: {dirpath: outputs/training/synthetic_retrieval/checkpoints, save_last: true, save_top_k: 0, every_n_train_steps: 100, enable_version_counter: false}
model:
  class_path: dran_lightning.lit.DRANRetrievalModule
  init_args:
    network:  # DRANConfig: the network and its per-level LM
      width: 0.25
      head_init: random
      num_iters: 10
      pad: 2
    lr: 3.0e-4
    pool_lr_scale: 10.0
    weight_decay: 1.0e-6
    margin: 0.7
    num_negatives: 5
    trainable: ^extractor\.(encoder\.4|embedding)\.
    init_from: outputs/training/synthetic_localization/checkpoints/last.ckpt
data:
  class_path: dran_lightning.datamodules.SyntheticRetrievalDataModule
  init_args:
    batch_size: 2
    num_workers: 1
    image_size: [128, 96]
    conditions: [day, overcast, dusk, night, night, night, winter, autumn]
    num_negatives: 5
    train_tuples: 2400
    val_tuples: 48
    augment: false
    seed: 0
