"""A smoke training run as 2 processes (localhost coordinator, one CPU device each) reaches the
parameters of the same run in 1 process: the documented multi-host launch, tested on one machine."""

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[1]
SCRIPT = textwrap.dedent('''
    import json, sys
    sys.path.insert(0, {repo!r})
    from sarm_jax import parallel
    parallel.maybe_initialize_distributed()  # before anything touches a device
    import jax
    from sarm_jax.configlib import load_config
    from sarm_jax.reward.train import train_and_evaluate
    c = load_config("configs/synthetic_sarm.py:smoke")
    c.evals = ()
    c.encoder.kind = "state"  # the conv encoder's compile would double the run, and sharding is the same
    data = sys.argv[2]
    if data != "-":
        for n in ("sparse", "dense"):
            c.data.datasets[n].path = f"{{data}}/{{n}}"
        c.eval.rollouts.path = f"{{data}}/rollouts"
    m = train_and_evaluate(c, sys.argv[1])
    print("RESULT", json.dumps({{"process": jax.process_index(), "processes": jax.process_count(),
                                 "devices": jax.device_count(), "loss": m["loss"], "steps": m["steps"]}}))
''')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _result(out: str) -> dict:
    import json

    lines = [line for line in out.splitlines() if line.startswith("RESULT ")]
    assert lines, out[-3000:]
    return json.loads(lines[-1][len("RESULT "):])


def _params(workdir: Path):
    from sarm_jax.reward.model import RewardModel

    _, learner = RewardModel.from_checkpoint(workdir)
    return int(learner.step), jax.device_get(learner.param_tree())


def test_two_processes_reach_the_one_process_parameters(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT.format(repo=str(REPO)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    one = subprocess.run([sys.executable, str(script), str(tmp_path / "one"), "-"], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    r1 = _result(one.stdout)
    assert (r1["processes"], r1["devices"]) == (1, 1)

    # Both processes read the datasets the first run generated (generation is not multi-process).
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, str(script), str(tmp_path / "two"), str(tmp_path / "one" / "data")],
                              env=dict(env, JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2",
                                       JAX_PROCESS_ID=str(i)),
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    results = [_result(out) for out, _ in outs]
    assert sorted(r["process"] for r in results) == [0, 1]
    assert all((r["processes"], r["devices"]) == (2, 2) for r in results)
    assert all(r["steps"] == r1["steps"] for r in results)
    assert all(abs(r["loss"] - r1["loss"]) < 1e-5 for r in results)

    s1, p1 = _params(tmp_path / "one")
    s2, p2 = _params(tmp_path / "two")
    assert s1 == s2 == int(r1["steps"])
    diff = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
    assert diff < 1e-5, diff

