"""Jobs that belong to no one package (`config.job` may name these or a package's
`train_and_evaluate`): dataset generation, import and labelling, and the staged experiments
(table3, raql_pretrain) that run other configs as their stages.  Each takes `(config,
workdir)` and returns a flat dict of final metrics (see `sarm_jax.launcher`)."""
