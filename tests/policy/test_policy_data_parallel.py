"""The RA-BC policy update sharded over 2 forced host devices equals the 1-device update."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.compile_bound

SCRIPT = textwrap.dedent('''
    import sys
    sys.path.insert(0, {tests!r})
    import jax, numpy as np
    assert jax.device_count() == 2, jax.devices()
    from policy_helpers import ACTION_DIM, OBS_DIM, STATS, make_batch, tiny_config
    from sarm_jax import parallel
    from sarm_jax.policy.learner import PolicyLearner

    def run(devices):
        mesh = parallel.make_mesh(devices)
        lrn = PolicyLearner.create(jax.random.PRNGKey(0), tiny_config(mode="rabc"), OBS_DIM, ACTION_DIM, STATS,
                                   kappa=0.02)
        lrn = parallel.replicate(lrn, mesh)
        infos = []
        for i in range(3):
            batch = parallel.shard_batch(make_batch(b=8, seed=i), mesh)
            lrn, info = lrn.update(batch)
            infos.append({{k: float(v) for k, v in info.items()}})
        spec = {{v.sharding.spec for v in batch.values()}}
        return jax.device_get((lrn.params, lrn.ema_params, lrn.welford)), infos, spec

    (p1, e1, w1), i1, _ = run(jax.devices()[:1])
    (p2, e2, w2), i2, spec = run(jax.devices())
    assert spec == {{jax.sharding.PartitionSpec("data")}}, spec
    diff = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves((p1, e1)), jax.tree.leaves((p2, e2))))
    print("max_param_diff", diff)
    for a, b in zip(i1, i2):
        for k in ("loss", "bc_loss", "weight_mean", "effective_batch_size", "rabc_mu", "rabc_sigma", "grad_norm"):
            assert abs(a[k] - b[k]) <= 1e-5 * max(1.0, abs(a[k])), (k, a[k], b[k])
    np.testing.assert_allclose(np.array(w1), np.array(w2), rtol=1e-6)
    assert i2[-1]["rabc_count"] == 24 and 0 < i2[0]["weight_mean"] < 1
    # Adam's normalisation turns reduction-order noise in near-zero gradient entries into
    # parameter differences of a fraction of the learning rate (1e-3).
    assert diff < 2e-4
''')


def test_two_devices_equal_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    tests = str(Path(__file__).resolve().parent)
    r = subprocess.run([sys.executable, "-c", SCRIPT.format(tests=tests)], env=env, capture_output=True,
                       text=True, timeout=900, cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "max_param_diff" in r.stdout
