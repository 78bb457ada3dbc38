"""Helpers shared by `configs/*.py` (big_vision style) and `launch.py`.

A config module defines `get_config(arg=None)` returning an `ml_collections.ConfigDict` with a
`job` field naming the library function that runs it, as `"package.module:function"`.  Job
functions take `(config, workdir)` and return a flat dict of final metrics (or None).

`--config=configs/x.py:smoke,task=unload` passes `"smoke,task=unload"` as `arg`;
`parse_arg` turns it into a ConfigDict of typed values.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from typing import Any, Callable

import ml_collections


class ConfigError(ValueError):
    """A config or config argument is not what the config module expects."""


def _coerce(key: str, text: str, default: Any):
    if isinstance(default, bool):
        low = text.lower()
        if low in ("1", "true", "yes", "y", "on"):
            return True
        if low in ("0", "false", "no", "n", "off"):
            return False
        raise ConfigError(f"config argument {key}={text!r}: expected a boolean")
    try:
        return type(default)(text) if default is not None else text
    except ValueError:
        raise ConfigError(f"config argument {key}={text!r}: expected {type(default).__name__}") from None


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
    """Parses `"smoke,task=unload"`: a bare word sets a boolean default to True.

    Every key must be declared in `defaults` (its type is taken from the default), so a typo in
    a variant name fails loudly instead of silently selecting the full run.
    """
    out = dict(defaults)
    for part in filter(None, (p.strip() for p in (arg or "").split(","))):
        key, eq, value = part.partition("=")
        key = key.strip()
        if key not in defaults:
            raise ConfigError(
                f"unknown config argument {key!r}; this config accepts {sorted(defaults)}"
            )
        if not eq:
            if not isinstance(defaults[key], bool):
                raise ConfigError(f"config argument {key!r} needs a value ({key}=...)")
            out[key] = True
        else:
            out[key] = _coerce(key, value.strip(), defaults[key])
    return ml_collections.ConfigDict(out)


def resolve_job(job: str, field: str = "job") -> Callable:
    """Imports `"package.module:function"`, the value of the config's `field`."""
    module_name, sep, fn_name = job.partition(":")
    if not sep or not module_name or not fn_name:
        raise ConfigError(f"config.{field} must look like 'package.module:function', got {job!r}")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ConfigError(f"config.{field} {job!r}: cannot import module {module_name!r} ({e})") from None
    fn = getattr(module, fn_name, None)
    if not callable(fn):
        raise ConfigError(f"config.{field} {job!r}: module {module_name!r} has no function {fn_name!r}")
    return fn


def apply_overrides(config: ml_collections.ConfigDict, overrides: dict[str, Any]) -> ml_collections.ConfigDict:
    """Returns a copy of `config` with dotted-key overrides applied; unknown keys are rejected."""
    config = ml_collections.ConfigDict(config.to_dict(), type_safe=True)
    for dotted, value in overrides.items():
        node = config
        *parents, leaf = dotted.split(".")
        for i, name in enumerate(parents):
            if name not in node or not isinstance(node[name], ml_collections.ConfigDict):
                raise ConfigError(f"override {dotted!r}: {'.'.join(parents[: i + 1])!r} is not a config section")
            node = node[name]
        if leaf not in node:
            raise ConfigError(f"override {dotted!r}: the config has no field {leaf!r} (fields: {sorted(node.keys())})")
        try:
            node[leaf] = value
        except TypeError as e:
            raise ConfigError(f"override {dotted!r}={value!r}: {e}") from None
    return config


class MissingDataError(FileNotFoundError):
    """A config points at data that is not on this machine; the message says what it needs."""


def check_data_paths(config: ml_collections.ConfigDict, config_name: str = "this config") -> None:
    """Fails early, before any job code runs, when `config.data.datasets[*].path` is missing.

    `datasets` is a section of named entries (or a list of them), each with a `path`;
    `config.data.missing_hint`
    explains what data the config needs and which config runs without it.
    """
    data = config.get("data", None)
    datasets = data.get("datasets", None) if isinstance(data, ml_collections.ConfigDict) else None
    if isinstance(datasets, ml_collections.ConfigDict):
        entries = [(name, datasets[name]) for name in datasets.keys()]
    else:
        entries = [(f"dataset {i}", e) for i, e in enumerate(datasets or [])]
    missing = []
    for name, entry in entries:
        if entry.get("generator", ""):  # made by the job itself when missing
            continue
        path = os.path.expanduser(str(entry.get("path", "") or ""))
        if not path or not os.path.exists(path):
            missing.append(f"  {entry.get('name', name)}: {path or '(no path set)'}")
    if missing:
        hint = data.get("missing_hint", "") if data is not None else ""
        raise MissingDataError(
            f"{config_name} needs data that is not on this machine:\n" + "\n".join(missing)
            + (f"\n{hint}" if hint else "")
        )


def load_config(spec: str) -> ml_collections.ConfigDict:
    """Loads `path/to/config.py[:arg]` the way `--config=` does (for tools and notebooks)."""
    path, _, arg = spec.partition(":")
    if not os.path.isfile(path):
        raise ConfigError(f"config file {path!r} does not exist")
    module_spec = importlib.util.spec_from_file_location(f"_config_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {path!r} defines no get_config(arg=None)")
    return module.get_config(arg or None) if arg else module.get_config()


def check_override_keys(config: ml_collections.ConfigDict, keys: list[str]) -> None:
    """Rejects `--config.a.b=...` overrides whose field does not exist, naming the valid ones."""
    for dotted in keys:
        node = config
        parts = dotted.split(".")
        for i, name in enumerate(parts):
            fields = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
            if not isinstance(node, ml_collections.ConfigDict) or name not in node:
                where = ".".join(parts[:i]) or "config"
                raise ConfigError(
                    f"unknown config field {dotted!r}: {where!r} has no field {name!r}"
                    + (f" (its fields: {', '.join(fields)})" if fields else "")
                )
            node = node[name]
