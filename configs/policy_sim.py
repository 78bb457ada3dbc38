r"""A diffusion policy on a simulated task's mixed-quality data, by BC or RA-BC, evaluated in MJX.

Commands:
  python launch.py --config=configs/policy_sim.py --workdir=workdirs/policy_bc_all
  python launch.py --config=configs/policy_sim.py:filtered --workdir=workdirs/policy_bc_filtered
  python launch.py --config=configs/policy_sim.py:rabc --workdir=workdirs/policy_rabc \
      --config.data.labels=<dataset>/progress/sarm.npz
  python launch.py --config=configs/policy_sim.py:smoke --workdir=/tmp/policy_smoke

Data: the task's all-data set of configs/make_sim_dataset.py:rabc (1,000 cube-lift episodes of
five operator profiles; `unload2` / `unload3`: 600 unload episodes with 2 / 3 cubes), generated
into <workdir>/data/ when `data.path` holds no dataset; `filtered` trains on its fastest 10% of
successful episodes (the paper's BC on D_2min).  RA-BC reads the per-frame progress that
whole-dataset labelling wrote for that set (configs/label_progress.py; `data.label_key`:
`progress_sparse` for SARM's sparse head, `progress` for ReWiND).  Evaluation: `eval.worlds`
MJX worlds at `eval.at_steps` (the paper's 20k / 40k analogue) and at the end; outputs as
listed in `sarm_jax.policy.train`.  The paper's Table 3 analogue over all of this:
configs/table3.py.

Variants (after ':', comma-separated): cube_lift (default) | unload2 | unload3; filtered; rabc;
smoke (a handful of episodes, a tiny UNet, a few steps, 4 worlds of 30 steps).
"""

import ml_collections

from configs import make_sim_dataset
from configs.policy_common import policy_config
from sarm_jax.configlib import ConfigError, parse_arg

TASKS = {"cube_lift": ("cube_lift", ""), "unload2": ("unload", "unload"), "unload3": ("unload", "unload")}


def set_entry(sim, spec, path: str | None = None) -> ml_collections.ConfigDict:
    """The dataset entry of set `spec` of the make_sim_dataset.py config `sim`: where it lives
    (`path`, default data/<name> under the workdir) and the generator settings that write it, so
    a run regenerates the same set when it is missing."""
    generate = {k: sim[k] for k in ("seed", "resolution", "cameras", "image_format", "batch_size", "sim_threads",
                                    "render_processes")}
    generate.update({k: spec[k] for k in ("task", "episodes", "profiles", "protocols", "annotate", "failures", "env")})
    return ml_collections.ConfigDict({
        "name": spec.name, "path": path or f"data/{spec.name}", "generator": "sim", "generate": generate,
        "subset": "", "labels": "", "label_key": "progress_sparse",
        "filtered_subset": spec.get("filtered_subset", ""),
    })


def data_entry(task_variant: str, smoke: bool) -> ml_collections.ConfigDict:
    """The generator entry of `task_variant`'s all-data set (make_sim_dataset.py:rabc)."""
    task, arg = TASKS[task_variant]
    sim = make_sim_dataset.get_config(",".join(x for x in ("rabc", arg, "smoke" if smoke else "") if x))
    spec = next(s for s in sim.sets if s.name.startswith("lift" if task == "cube_lift" else task_variant))
    return set_entry(sim, spec)


def get_config(arg=None):
    a = parse_arg(arg, cube_lift=False, unload2=False, unload3=False, filtered=False, rabc=False, smoke=False)
    chosen = [t for t in TASKS if a[t]] or ["cube_lift"]
    if len(chosen) > 1:
        raise ConfigError(f"choose one task variant of {sorted(TASKS)}, got {chosen}")
    variant = chosen[0]
    c = policy_config()
    c.job = "sarm_jax.policy.train:train_and_evaluate"
    # RA-BC's label file, and a checkpoint in the workdir of other settings, are refused before
    # the launcher writes anything.
    c.check_workdir = "sarm_jax.policy.train:check_workdir"
    c.task = TASKS[variant][0]
    c.env = ml_collections.ConfigDict({"n_cubes": int(variant[-1])} if c.task == "unload" else {})
    c.data = data_entry(variant, a.smoke)
    if a.filtered:
        c.data.subset = c.data.filtered_subset
    c.mode = "rabc" if a.rabc else "bc"
    c.eval = ml_collections.ConfigDict({
        "worlds": 256,  # [paper: 12 trials per cell; ours: 256 worlds for tight intervals]
        "max_steps": 0,  # 0: the task's episode limit (cube-lift: 1,000 control steps)
        "at_steps": (20_000, 40_000),  # [paper] checkpoints at 20k and 40k steps
        "step_limits": (),  # () : 1/5, 3/5 and all of the limit (the paper's 1/3/5-minute criteria, scaled)
        "seed": 10_000,  # evaluation worlds are drawn from their own key stream
        "render": True,  # a strip of frames of 4 worlds per evaluation
    })
    if a.smoke:
        c.model.unet.down_dims = (16, 32)
        c.model.unet.diffusion_step_embed_dim = 16
        c.train.batch_size = 8
        c.train.num_steps = 6
        c.train.warmup_steps = 2
        c.train.log_every_steps = 1
        c.train.checkpoint_every_steps = 3
        c.eval.update(worlds=4, max_steps=30, at_steps=(3,), render=True)
    return c
