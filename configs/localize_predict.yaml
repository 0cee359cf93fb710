# dran predict --config configs/localize_predict.yaml
# Localize the queries of a list in a COLMAP map with Lightning (several GPUs / nodes: set
# trainer.devices / trainer.num_nodes / trainer.strategy). The paths below are those `dran demo`
# writes; override them on the command line, e.g. --model.init_args.sfm MY/sfm.
trainer:
  accelerator: auto
  devices: 1
  logger: false
  default_root_dir: outputs/predict  # where LightningCLI saves the resolved config.yaml
  callbacks:
    - class_path: dran_lightning.callbacks.pose_writer.PoseWriter
      init_args:
        output: outputs/predict/poses.txt
model:
  class_path: dran_lightning.lit.LocalizationPredictModule
  init_args:
    sfm: outputs/demo/benchmark/sfm
    images: outputs/demo/benchmark/images
    checkpoint: null  # the embedded default weights
    database: outputs/demo/database.h5
    options:  # LocalizerOptions fields (dran localize --print_config lists them all)
      mode: full
      num_candidates: 5
data:
  class_path: dran_lightning.datamodules.queries.QueryListDataModule
  init_args:
    queries: outputs/demo/benchmark/queries_with_intrinsics.txt
    images: outputs/demo/benchmark/images
    batch_size: 4
