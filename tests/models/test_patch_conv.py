"""`PatchConv`: the conv encoder's convolution as a patch matrix product, equal to `nn.Conv`."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.models.transformer import PatchConv

pytestmark = pytest.mark.compile_bound


@pytest.mark.parametrize("size,channels,features", [(64, 3, 32), (16, 32, 64), (7, 3, 5), (2, 8, 4)])
def test_patch_conv_is_nn_conv(size, channels, features):
    """Same parameter names, shapes and initial values as nn.Conv(features, (3, 3), strides 2,
    'SAME'), and the same outputs and input gradients for any parameters, odd sizes included."""
    x = jax.random.normal(jax.random.PRNGKey(1), (3, size, size, channels))
    conv, patch = nn.Conv(features, (3, 3), strides=(2, 2)), PatchConv(features)
    p_conv, p_patch = conv.init(jax.random.PRNGKey(0), x), patch.init(jax.random.PRNGKey(0), x)
    assert jax.tree.map(np.shape, p_conv) == jax.tree.map(np.shape, p_patch)
    for a, b in zip(jax.tree.leaves(p_conv), jax.tree.leaves(p_patch)):
        np.testing.assert_array_equal(a, b)
    params = jax.tree.map(lambda v: v + jax.random.normal(jax.random.PRNGKey(2), v.shape), p_conv)
    want, got = conv.apply(params, x), patch.apply(params, x)
    assert got.shape == want.shape == (3, -(-size // 2), -(-size // 2), features)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    g_want = jax.grad(lambda v: jnp.sum(conv.apply(params, v) ** 2))(x)
    g_got = jax.grad(lambda v: jnp.sum(patch.apply(params, v) ** 2))(x)
    np.testing.assert_allclose(g_got, g_want, rtol=1e-4, atol=1e-5 * float(jnp.abs(g_want).max()))
