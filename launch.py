"""Runs a config: `python launch.py --config=configs/<x>.py[:variant] --workdir=<dir>`.

Any field can be overridden with `--config.a.b=value`; unknown fields are rejected.  The job
named by `config.job` does the work (see `sarm_jax.launcher`); a config that declares a sweep
runs each variant into `workdir/<variant>/` and writes `summary.{csv,md}`.

A user error (a bad config value, a malformed dataset or annotation file; see
`launcher.USER_ERRORS`) prints one line `error: ...`; `--verbose_errors` or `SARM_TRACEBACK=1`
shows its traceback instead.  Ctrl-C prints the step the run can resume from, and a finished
run prints the directories its outputs are in.
"""

import os
import re
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from sarm_jax import configlib, launcher

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file, optionally path.py:variant.", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for outputs, checkpoints and metrics.")
_ONLY = flags.DEFINE_list("only", [], "Run only these sweep variants.")
_VERBOSE_ERRORS = flags.DEFINE_bool(
    "verbose_errors", False, "Show the traceback of user errors (also: environment SARM_TRACEBACK=1)."
)
flags.mark_flags_as_required(["config", "workdir"])


def _env_traceback() -> bool:
    return os.environ.get("SARM_TRACEBACK", "").strip().lower() not in ("", "0", "false", "no")


def _argv_verbose(argv: list[str]) -> bool:
    """`--verbose_errors` as absl would read it, for use before absl has parsed the flags."""
    on = False
    for arg in argv[1:]:
        name, eq, value = arg.lstrip("-").partition("=")
        if name == "verbose_errors":
            on = not eq or value.lower() in ("1", "true", "t", "yes", "y")
        elif name == "noverbose_errors":
            on = False
    return on


def _precheck(argv: list[str]) -> None:
    """Clear errors for a missing config file or an unknown override, before absl's own parse."""
    spec, keys = None, []
    for i, arg in enumerate(argv[1:], 1):
        if arg.startswith("--config="):
            spec = arg.split("=", 1)[1]
        elif arg == "--config" and i + 1 < len(argv):
            spec = argv[i + 1]
        elif m := re.match(r"--config\.([^=]+)", arg):
            keys.append(m.group(1))
    if spec is None:
        return
    try:
        configlib.check_override_keys(configlib.load_config(spec), keys)
    except configlib.ConfigError as e:
        if _env_traceback() or _argv_verbose(argv):
            raise
        sys.exit(f"error: {e}")


def main(argv):
    del argv
    if not flags.FLAGS["verbosity"].present:  # library INFO logs (orbax, absl) drown the job's output
        logging.set_verbosity(logging.WARNING)
    name = config_flags.get_config_filename(flags.FLAGS["config"])
    try:
        result = launcher.run(_CONFIG.value, _WORKDIR.value, _ONLY.value, config_name=name)
    except KeyboardInterrupt:
        if _VERBOSE_ERRORS.value or _env_traceback():
            raise
        print(launcher.interrupted_message(_WORKDIR.value), file=sys.stderr)
        sys.exit(130)  # the shell's status for a process ended by SIGINT
    except Exception as e:
        if _VERBOSE_ERRORS.value or _env_traceback() or not launcher.is_user_error(e):
            raise
        sys.exit(f"error: {e}")
    if isinstance(result, list):  # a sweep: fail loudly if any variant failed
        failed = [row["variant"] for row in result if row["status"] != "ok"]
        if failed:
            sys.exit(f"error: sweep variants failed: {failed} (see {_WORKDIR.value}/summary.md)")
    print(f"outputs in {', '.join(str(p) for p in launcher.output_dirs(_CONFIG.value, _WORKDIR.value))}")


if __name__ == "__main__":
    _precheck(sys.argv)
    app.run(main)
