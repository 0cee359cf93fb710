# dran benchmark aachen: the paper's Aachen Day-Night settings (the reference's run_Aachen,
# reference-spec 8.2). Flags on the command line override these; --config replaces this file.
# The LM pad is the checkpoint's (import-weights --dran records Aachen's 1).
# The reference's retrieval adds multi-scale descriptors and the learned Lw whitening of
# SfM-120k, which these options do not express: retrieval here is single-scale, unwhitened.
retrieval_top_k: 50   # the reference's pairs file: 50 keyframes per query
num_candidates: 5     # num_dbs: keyframes re-ranked by sparse-to-dense matching + PnP
ratio_factor: 0.12    # s2dhm_factor
lm_iters: 150         # LM iterations per level
