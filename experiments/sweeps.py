r"""The paper's comparison and ablation sweeps, by name, over a base config.

Command (`NAME` below; `base=` any config with the same fields, paths from the repo root;
`base_arg=` its variant, several joined by '+' (`base_arg=small+state`); `seeds=N` trains every
variant with seeds 0..N-1 into <variant>_seed<k>/):
  python launch.py --config=experiments/sweeps.py:table1 --workdir=workdirs/table1
  python launch.py --config=experiments/sweeps.py:table1,base=configs/sim_sarm.py,base_arg=demo --workdir=...
  python launch.py --config=experiments/sweeps.py:frame_gap --workdir=workdirs/sweep_frame_gap
  python launch.py --config=experiments/sweeps.py:layers,base=configs/sim_sarm.py --workdir=...
  python launch.py --config=experiments/sweeps.py:table1,base=configs/sim_sarm.py,base_arg=small+state,seeds=3 \
      --workdir=workdirs/table1_state
  python launch.py --config=experiments/sweeps.py:table1,base=configs/sim_sarm.py,\
base_arg=small+state+mixed_rollouts,seeds=3,checkpoints=workdirs/table1_state --workdir=workdirs/table1_state_mixed

`checkpoints=DIR` evaluates the models of the finished sweep in DIR (its variants' checkpoints)
instead of training new ones, e.g. on another rollout set (link DIR's data/sparse and data/dense
into the new workdir's data/ to keep the same hold-out).

Each variant runs into <workdir>/<variant>/ (finished variants are skipped on a rerun; `--only=a,b`
runs some) and <workdir>/summary.{csv,md} tabulates their final metrics.  Where the base generates
its data (the simulated tasks), every variant reads the same <workdir>/data/ (a link to another
sweep's data/ over the same base reuses it).

Sweeps:
  table1             SARM, ReWiND, Dense-only, Sparse-only, w/o rewind, SARM (VB): the paper's
                     Table 1.  Every variant reads the same generated data (<workdir>/data/);
                     single-scheme models are cross-validated (dense-only on the sparse
                     hold-out, sparse-only on the dense one); SARM (VB) evaluates the SARM model
                     on copies whose frame brightness is perturbed by up to +-0.3 (left out when
                     the base's encoder reads simulator state, not pixels).  Default base:
                     configs/synthetic_sarm.py.  `experiments.tables.reward_table` tabulates it
                     over seeds (notebooks/02_table1.ipynb).
  frame_gap          gap between observation steps: half, the base's, double (the recipe's 30:
                     15 / 30 / 60 frames; a base gap of 1, the simulated cube-lift's: 1 / 2 / 4).
  recipe             the base recipe beside a learning rate of 1e-4, 4 epochs, an EMA of the
                     parameters (decay 0.999), frame shifts of up to 4 pixels; ReWiND at 1e-4
                     and at 4 epochs; then shifts of 8 pixels, 4-pixel shifts for 4 epochs,
                     and ReWiND with the shifts (pixel bases: configs/sim_sarm.py).
  layers             2 / 4 / 8 (paper default) / 12 transformer layers.
  observation_steps  4 / 8 / 12 steps over the base's window span (steps x gap; the recipe's
                     8 x 30 = 8 s at 30 fps: gap 60 / 30 / 20), gaps rounded, at least 1.
  joint_state        with and without the joint-state token.
  wrist_cameras      the top camera alone, or with both wrist cameras.
  raql_eta           RA-QL's Q-term weight eta 0.05 / 0.2 / 1.0 (Diffusion-QL tunes it per task;
                     good data wants a small one).  Default base: configs/raql.py (pass
                     base_arg=offline or online and the run's --config.pretrained / data fields).
The ablations' default base is the paper's recipe, configs/tshirt_sarm.py.
"""

from pathlib import Path

from sarm_jax.configlib import ConfigError, load_config, parse_arg
from sarm_jax.reward.data import reads_images

REPO = Path(__file__).resolve().parents[1]

SWEEPS = {
    "table1": [
        ("SARM", {}),
        ("ReWiND", {"model.kind": "rewind"}),
        ("Dense", {"data.train_on": ("dense",), "eval.holdout_from": ("sparse",)}),
        ("Sparse", {"data.train_on": ("sparse",), "eval.holdout_from": ("dense",)}),
        ("wo_rewind", {"window.rewind_prob": 0.0}),
        ("SARM_VB", {"eval.brightness": 0.3, "eval.checkpoint": "../SARM"}),
    ],
    # Training-recipe changes that may make a pixel SARM train the same way every seed, each
    # against the base recipe, and ReWiND given the same care.
    "recipe": [
        # In the order a cut-off campaign should have them: the twice-as-long arms last.
        ("SARM", {}),
        ("ema", {"model.ema_decay": 0.999}),
        ("shift4", {"train.random_shift": 4}),
        ("lr1e-4", {"train.learning_rate": 1e-4}),
        ("ReWiND_lr1e-4", {"model.kind": "rewind", "train.learning_rate": 1e-4}),
        ("epochs4", {"train.epochs": 4}),
        ("ReWiND_epochs4", {"model.kind": "rewind", "train.epochs": 4}),
        # The shift won alone (rho 0.73 against 0.23, 5 seeds): ReWiND with it, a wider one,
        # and the shift with the other arm that won, 4 epochs.
        ("ReWiND_shift4", {"model.kind": "rewind", "train.random_shift": 4}),
        ("shift8", {"train.random_shift": 8}),
        ("shift4_epochs4", {"train.random_shift": 4, "train.epochs": 4}),
        ("ReWiND_shift4_epochs4", {"model.kind": "rewind", "train.random_shift": 4, "train.epochs": 4}),
    ],
    "layers": [(f"layers{n}", {"model.num_layers": n}) for n in (2, 4, 8, 12)],
    "joint_state": [("joint_state", {"data.use_joint_state": True}),
                    ("vision_only", {"data.use_joint_state": False})],
    "wrist_cameras": [("top_only", {"data.cameras": ("top",)}),
                      ("top_and_wrists", {"data.cameras": ("top", "left_wrist", "right_wrist")})],
    "raql_eta": [(f"eta{e}", {"rl.eta": e}) for e in (0.05, 0.2, 1.0)],
}
DEFAULT_BASE = {"table1": "configs/synthetic_sarm.py", "raql_eta": "configs/raql.py"}


def window_sweeps(window) -> dict:
    """The sweeps over the observation window, on the base config's own time scale."""
    g, n = int(window.frame_gap), int(window.observation_steps)
    gaps = (g // 2, g, 2 * g) if g >= 2 else (g, 2 * g, 4 * g)
    span = n * g
    return {
        "frame_gap": [(f"gap{x}", {"window.frame_gap": x}) for x in gaps],
        "observation_steps": [(f"steps{k}", {"window.observation_steps": k,
                                             "window.frame_gap": max(1, round(span / k))}) for k in (4, 8, 12)],
    }


WINDOW_SWEEPS = ("frame_gap", "observation_steps")
SUMMARY_COLUMNS = {"table1": ("demo_mse", "rollout_rho", "SE", "PSE", "FE", "holdout_episodes", "steps")}


def generates_its_data(config) -> bool:
    """Whether the base generates every dataset and its evaluation rollouts (the simulated tasks):
    then no variant of a sweep changes the data, and all of them share one copy."""
    rollouts = config.eval.get("rollouts") if "eval" in config else None
    return (bool(rollouts) and bool(rollouts.get("generate"))
            and all(bool(d.get("generate")) for d in config.data.datasets.values()))


def with_seeds(variants: list, seeds: int) -> list:
    """Each variant once per training seed 0..seeds-1, named `<variant>_seed<k>`; a variant that
    evaluates another's checkpoint (SARM (VB)) reads the same seed's."""
    out = []
    for name, overrides in variants:
        for k in range(seeds):
            o = dict(overrides, seed=k)
            if "eval.checkpoint" in o:
                o["eval.checkpoint"] = f"{o['eval.checkpoint']}_seed{k}"
            out.append((f"{name}_seed{k}", o))
    return out


def evaluating(variants: list, checkpoints: str) -> list:
    """Each variant evaluates the model its namesake trained in the finished sweep at
    `checkpoints` (a variant that already reads another's checkpoint, SARM (VB), reads that
    one's there) instead of training: the same models on other rollouts."""
    root = Path(checkpoints).expanduser().resolve()
    if not root.is_dir():
        raise ConfigError(f"checkpoints={checkpoints}: not a directory (expected a finished sweep's workdir)")
    out = []
    for name, overrides in variants:
        source = Path(overrides.get("eval.checkpoint", name)).name
        if not (root / source).is_dir():
            raise ConfigError(f"checkpoints={checkpoints}: no run {source!r} there for variant {name!r}")
        out.append((name, {**overrides, "eval.checkpoint": str(root / source)}))
    return out


def get_config(arg=None):
    names = sorted({*SWEEPS, *WINDOW_SWEEPS})
    a = parse_arg(arg, base="", base_arg="", seeds=0, checkpoints="", **{name: False for name in names})
    chosen = [name for name in names if a[name]]
    if len(chosen) != 1:
        raise ConfigError(f"name one sweep after ':' (e.g. experiments/sweeps.py:table1); sweeps: {names}")
    name = chosen[0]
    base = Path(a.base or DEFAULT_BASE.get(name, "configs/tshirt_sarm.py"))
    base = base if base.is_absolute() else REPO / base
    base_arg = a.base_arg.replace("+", ",")
    config = load_config(f"{base}:{base_arg}" if base_arg else str(base))
    variants = window_sweeps(config.window)[name] if name in WINDOW_SWEEPS else SWEEPS[name]
    if name == "table1" and not reads_images(config.encoder.kind):
        variants = [(v, o) for v, o in variants if "eval.brightness" not in o]  # brightness perturbs pixels only
    if a.seeds < 0:
        raise ConfigError(f"seeds={a.seeds}: need a count of training seeds >= 1 (or 0: the base config's seed only)")
    if a.seeds:
        variants = with_seeds(variants, a.seeds)
    if a.checkpoints:
        variants = evaluating(variants, a.checkpoints)
    config.sweep = [{"name": variant, "overrides": dict(overrides)} for variant, overrides in variants]
    if name == "table1" or generates_its_data(config):
        # Every variant reads the same generated datasets and rollouts, one level above its workdir.
        for dataset in config.data.datasets.keys():
            config.data.datasets[dataset].path = f"../data/{dataset}"
        config.eval.rollouts.path = "../data/rollouts"
        if config.eval.paced.generator:
            config.eval.paced.path = "../data/paced"
    if name in SUMMARY_COLUMNS:
        config.summary_columns = SUMMARY_COLUMNS[name]
    return config
