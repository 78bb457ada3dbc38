"""Shared by the ablation sweep configs: load the base config and attach the variants."""

from pathlib import Path

from sarm_jax.configlib import load_config, parse_arg

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BASE = "configs/tshirt_sarm.py"


def sweep_config(arg, variants):
    """`arg` may name the base config: `base=configs/x.py,base_arg=smoke` (paths from the repo root)."""
    arg = parse_arg(arg, base=DEFAULT_BASE, base_arg="")
    base = Path(arg.base)
    base = base if base.is_absolute() else REPO / base
    config = load_config(f"{base}:{arg.base_arg}" if arg.base_arg else str(base))
    config.sweep = [{"name": name, "overrides": dict(overrides)} for name, overrides in variants]
    return config
