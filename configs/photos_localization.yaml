# Stage 3 of the real recipe of scripts/train_default_weights.sh (RECIPE=real): the
# procedural model's localization branch continues on the photo-textured world with real-camera
# effects (dran_lightning/world/photos.py; appearance.photographic), before the real
# photographs of stage 4 (configs/finetune_colmap.yaml on a map of ../shared/data/sacre_coeur).
#   dran fit --config configs/photos_localization.yaml \
#     --model.init_args.init_from outputs/real/dran_procedural.ckpt
# What is trained is the paper's localization branch (head, decoder, adaptation, uncertainty,
# damping; the hypercolumn matching loss trains the head's part of the hypercolumns): the
# encoder, blocks 0-3 from stage 1 and conv5 + GeM from stage 2, stays frozen, so the retrieval
# descriptors of stage 2 keep their meaning and no retrieval stage has to follow. Learning rate
# a third of stage 1's (a continuation), the rest as stage 1 (configs/synthetic_localization.yaml).
seed_everything: 0
trainer:
  accelerator: cpu
  max_steps: 400
  val_check_interval: 200
  check_val_every_n_epoch: null
  limit_val_batches: 8
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value
  enable_progress_bar: false
  logger:
    class_path: pytorch_lightning.loggers.TensorBoardLogger
    init_args: {save_dir: outputs/training, name: photos_localization}
  callbacks:
    - class_path: pytorch_lightning.callbacks.ModelCheckpoint
      init_args: {dirpath: outputs/training/photos_localization/checkpoints, save_last: true, save_top_k: 0, every_n_train_steps: 50, enable_version_counter: false}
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
    trainable: ^extractor\.(head|decoder|adaptation|uncertainty)\.|^optimizer\.
    match_weight: 1.0
    match_temperature: 0.05
    init_from: outputs/real/dran_procedural.ckpt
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
    textures: photos
    camera_effects: true
