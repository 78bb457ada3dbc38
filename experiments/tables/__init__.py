"""Tables from finished runs' workdirs, on the command line: Table 1 and its ablations over
training seeds (`reward_table`) and where the rollout errors come from (`rollout_errors`)."""
