"""The sharded training step on 2 devices gives the single-device result (forced CPU devices)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.compile_bound

SCRIPT = textwrap.dedent('''
    import jax, numpy as np
    assert jax.device_count() == 2, jax.devices()
    sys_path = {tests!r}
    import sys; sys.path.insert(0, sys_path)
    from test_sarm_model import BACKBONE, NUM_STAGES, make_batch
    from sarm_jax import parallel
    from sarm_jax.reward.sarm_learner import SARMLearner, make_optimizer, pad_priors

    batch = make_batch(b=4)
    def run(devices, fused=False):
        mesh = parallel.make_mesh(devices)
        lrn = SARMLearner.create(jax.random.PRNGKey(0), batch, NUM_STAGES,
                                 pad_priors([np.full(3, 1 / 3), np.full(5, 0.2)]), BACKBONE,
                                 make_optimizer(1e-3, 1e-3, 100, 5, 1.0), head_dim=16,
                                 fused=fused)
        lrn = parallel.replicate(lrn, mesh)
        step = jax.jit(lambda l, b: l.update(b), donate_argnums=0)
        norms = []
        for i in range(3):
            lrn, info = step(lrn, parallel.shard_batch(make_batch(seed=i, b=4), mesh))
            norms.append(float(info["grad_norm"]))
        shardings = {{v.sharding.spec == jax.sharding.PartitionSpec("data")
                      for v in parallel.shard_batch(batch, mesh).values()}}
        # Per-model tree: the fused learner stores the tensors paired and packed.
        return jax.device_get(lrn.param_tree()), float(info["loss"]), shardings, np.array(norms)
    p1, l1, _, n1 = run(jax.devices()[:1])
    p2, l2, s2, n2 = run(jax.devices())
    assert s2 == {{True}}, s2
    diff = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
    print("max_param_diff", diff, "loss", l1, l2)
    # Gradients agree to float precision; Adam's normalisation turns reduction-order noise in
    # near-zero gradient entries into parameter differences of a fraction of the lr (1e-3).
    np.testing.assert_allclose(n1, n2, rtol=1e-5)
    assert abs(l1 - l2) < 1e-5 and diff < 2e-4
    # The fused (vmapped two-backbone) step, sharded over both devices, is the same step too.
    p3, l3, _, n3 = run(jax.devices(), fused=True)
    diff3 = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p3)))
    print("fused_max_param_diff", diff3)
    np.testing.assert_allclose(n1, n3, rtol=1e-5)
    assert abs(l1 - l3) < 1e-5 and diff3 < 2e-4
''')


def test_two_devices_equal_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    tests = str(Path(__file__).resolve().parent)
    r = subprocess.run([sys.executable, "-c", SCRIPT.format(tests=tests)], env=env, capture_output=True,
                       text=True, timeout=600, cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "max_param_diff" in r.stdout and "fused_max_param_diff" in r.stdout
