"""The functions that `config.job` names: each takes `(config, workdir)` and returns a flat
dict of final metrics (see `sarm_jax.launcher`)."""
