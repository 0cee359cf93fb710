# dran benchmark aachen: the paper's Aachen Day-Night settings (the reference's run_Aachen,
# docs/reference.md §8.2). Flags on the command line override these; --config replaces this file.
# The LM pad is the checkpoint's (import-weights --dran records Aachen's 1).
# Retrieval here is ours: the hypercolumn's regional descriptor, with a PCA whitening learned on
# the map (whitening: auto, 4,328 keyframes); the reference's is the conv5 GeM (descriptor:
# global) at three scales (multiscale: true) with the learned Lw whitening of SfM-120k
# (whitening: file, whitening_file: sfm120k_whiten_ms.pth, a file the user has).
# The ratio test is ours (k = int(0.003 h w) on centred hypercolumns, docs/reference.md §12): the
# reference's s2dhm_factor (0.12) accepts nearly every point with centring. --preset
# reference-aachen --whitening-file sfm120k_whiten_ms.pth gives the reference's own steps.
options:  # LocalizerOptions fields, as model.init_args.options of dran predict
  retrieval_top_k: 50   # the reference's pairs file: 50 keyframes per query
  num_candidates: 5     # num_dbs: keyframes re-ranked by sparse-to-dense matching + PnP
  lm_iters: 150         # LM iterations per level
