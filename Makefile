# The two commands of the README: `make demo` (main job) and `make test` (test suite).
# Each sets up everything it needs on a fresh machine (system packages, .venv, the exact
# versions of requirements.lock) and is idempotent: the venv is reinstalled only when the lock
# or pyproject.toml changes.  `make lock` re-resolves the lock from pyproject.toml's ranges.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
WORKDIR ?= workdirs/demo
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test setup lock system-deps clean

# Main job (about 10 min on 2 CPU cores): annotations -> labels; MJX cube-lift data ->
# SARM and ReWiND trained and evaluated (pictures); per-frame progress labels; then the
# short table (table1.md; every metric in summary.csv and table1.csv) and what it can decide.
demo: $(STAMP)
	$(PY) launch.py --config=configs/label_demo.py:smoke --workdir=$(WORKDIR)/annotation_labels
	$(PY) launch.py --config=experiments/sweeps.py:table1,base=configs/sim_sarm.py,base_arg=demo \
	    --only=SARM,ReWiND --workdir=$(WORKDIR)
	$(PY) launch.py --config=configs/label_progress.py --workdir=$(WORKDIR)/label_progress \
	    --config.checkpoint=../SARM --config.dataset=../data/sparse
	@$(PY) -m experiments.tables.reward_table $(WORKDIR) $(WORKDIR)/table1 --short

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=30 tests

setup: $(STAMP)

# Offscreen MuJoCo rendering needs EGL with Mesa's software driver.
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL.so.1' || ! ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then \
	  echo "installing EGL/Mesa for offscreen rendering"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libegl1 libgl1-mesa-dri libgles2 >/dev/null; \
	fi

$(STAMP): requirements.lock pyproject.toml | system-deps
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), f"Python >= 3.11 needed, {sys.version.split()[0]} found"'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The lock: exact versions of everything, test extras included, resolved by pip-tools from
# pyproject.toml (pip's resolver, so torch's CPU wheel on the local find-links path is chosen).
lock:
	test -x $(VENV)-lock/bin/pip-compile || ($(PYTHON) -m venv $(VENV)-lock && $(VENV)-lock/bin/pip install -q pip-tools==7.7.0)
	$(VENV)-lock/bin/pip-compile -q --upgrade --allow-unsafe --extra test --strip-extras --no-emit-find-links \
	    --no-emit-index-url -o requirements.lock pyproject.toml

clean:
	rm -rf $(VENV) $(VENV)-lock workdirs
