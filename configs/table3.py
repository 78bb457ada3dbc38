r"""The paper's Table 3 analogue: BC vs RA-BC policies on mixed-quality simulated data.

Command:
  python launch.py --config=configs/table3.py --workdir=workdirs/table3              # cube-lift
  python launch.py --config=configs/table3.py:all --workdir=workdirs/table3          # + unload 2 / 3 cubes
  python launch.py --config=configs/table3.py:smoke --workdir=/tmp/table3_smoke      # CI size

`stages.<task>` holds every stage's own config, each run into `<workdir>/<task>/<stage>/`
(sarm_jax/jobs/table3.py), its paths relative to that directory:
  data                  the all-data set of five operator profiles (configs/make_sim_dataset.py:rabc);
  reward_<rm>           SARM and ReWiND (configs/sim_sarm.py) trained on the task's own annotated
                        demonstrations, generated into ../data/reward_<set>;
  label_<rm>            every frame of the all-data set labelled by that model
                        (configs/label_progress.py), into data/<set>/progress/<rm>.npz;
  <method>.seed<k>      the policies (configs/policy_sim.py): BC on all data, BC on the fastest
                        10% of the successful episodes (the paper's D_2min), RA-BC with ReWiND
                        progress and RA-BC with SARM progress, x `seeds`, each evaluated in 256
                        MJX worlds at 20k and 40k steps.
A stage field is overridden on the command line by its place in the tree, e.g.
--config.stages.cube_lift.reward_sarm.train.max_steps=2000.  The job writes table3.csv / .md
(pooled success with Wilson 95% intervals, the seeds' spread, the 12-trial format) and every
stage's own outputs; the notebook notebooks/03_table3.ipynb rebuilds the table and curves.
A rerun continues where it stopped (finished stages are skipped).

Variants: `all` (three tasks), `smoke` (a handful of episodes, tiny models, one seed).
"""

import ml_collections

from configs import label_progress, make_sim_dataset, policy_sim, sim_sarm
from sarm_jax.configlib import parse_arg

# Per method: the policy's variant of configs/policy_sim.py and, for RA-BC, the reward model
# whose labels weight it and the label file's key for that model's progress.
METHODS = {
    "BC_all": {"mode": "bc"},
    "BC_filtered": {"mode": "bc", "filtered": True},
    "RABC_ReWiND": {"mode": "rabc", "reward": "rewind", "label_key": "progress"},
    "RABC_SARM": {"mode": "rabc", "reward": "sarm", "label_key": "progress_sparse"},
}
REWARD_MODELS = ("sarm", "rewind")


def _variant(*words) -> str:
    return ",".join(w for w in words if w)


def data_stage(task: str, smoke: bool) -> ml_collections.ConfigDict:
    """configs/make_sim_dataset.py:rabc reduced to `task`'s all-data set, written into data/."""
    sim = make_sim_dataset.get_config(_variant("rabc", "unload" if task.startswith("unload") else "",
                                               "smoke" if smoke else ""))
    name = policy_sim.data_entry(task, smoke).name
    sim.sets = tuple(s for s in sim.sets if s.name == name)
    return sim


def reward_stage(task: str, kind: str, smoke: bool) -> ml_collections.ConfigDict:
    """configs/sim_sarm.py for `task` (SARM or ReWiND), its generated data under ../data/."""
    c = sim_sarm.get_config(_variant("unload" if task.startswith("unload") else "", "smoke" if smoke else "",
                                     "rewind" if kind == "rewind" else "") or None)
    entries = [(n, c.data.datasets[n]) for n in c.data.datasets.keys()] + [("rollouts", c.eval.rollouts),
                                                                           ("paced", c.eval.paced)]
    for name, entry in entries:
        entry.path = f"../data/reward_{name}"
        if task.startswith("unload"):
            entry.generate.env = {"n_cubes": int(task[-1])}
    if smoke:  # the pipeline's check: test_table1 and test_sim_pipeline run the rollout and paced evaluators
        c.evals = ("demo_mse",)
    return c


def label_stage(kind: str, dataset: str, smoke: bool) -> ml_collections.ConfigDict:
    """configs/label_progress.py: the model of ../reward_<kind> labels the all-data set."""
    c = label_progress.get_config("smoke" if smoke else None)
    c.checkpoint, c.dataset, c.name = f"../reward_{kind}", f"../{dataset}", kind
    return c


def policy_stage(task: str, method: str, seed: int, smoke: bool) -> ml_collections.ConfigDict:
    """configs/policy_sim.py for `method`, reading ../../data/<set> (and its labels, for RA-BC)."""
    m = METHODS[method]
    c = policy_sim.get_config(_variant(task, "rabc" if m["mode"] == "rabc" else "",
                                       "filtered" if m.get("filtered") else "", "smoke" if smoke else ""))
    c.seed = int(seed)
    c.data.path = f"../../data/{c.data.name}"
    c.packed_job = "sarm_jax.policy.train:train_and_evaluate_many"
    if m["mode"] == "rabc":
        c.data.labels = f"{c.data.path}/progress/{m['reward']}.npz"
        c.data.label_key = m["label_key"]
    return c


def task_stages(task: str, seeds, smoke: bool) -> ml_collections.ConfigDict:
    s = ml_collections.ConfigDict()
    s.data = data_stage(task, smoke)
    dataset = f"data/{s.data.sets[0].name}"
    for kind in REWARD_MODELS:
        s[f"reward_{kind}"] = reward_stage(task, kind, smoke)
        s[f"label_{kind}"] = label_stage(kind, dataset, smoke)
    for method in METHODS:
        s[method] = ml_collections.ConfigDict({f"seed{k}": policy_stage(task, method, k, smoke) for k in seeds})
    return s


def get_config(arg=None):
    a = parse_arg(arg, all=False, smoke=False)
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.jobs.table3:run"
    tasks = ("cube_lift", "unload2", "unload3") if a.all else ("cube_lift",)
    seeds = (0,) if a.smoke else (0, 1, 2)  # [paper: 3 training seeds]
    c.stages = ml_collections.ConfigDict({task: task_stages(task, seeds, a.smoke) for task in tasks})
    return c
