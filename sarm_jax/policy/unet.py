"""Chi et al.'s 1-D conditional UNet denoiser (`ConditionalUnet1D`) in flax.linen.

The noisy action chunk [B, H, A] is a sequence of H steps with A channels (flax's channels-last
layout). A global condition, the diffusion step's sinusoidal embedding passed through an MLP
(dim -> 4 dim -> dim, Mish) concatenated with the flattened normalised observation history
[B, n_obs * D], modulates every residual block by FiLM: a per-channel scale and bias
(Chi's ``cond_predict_scale=True``) applied after the block's first convolution.

Structure, as in the reference: for ``down_dims = (d1, ..., dL)`` the encoder has L levels of
two residual blocks each, followed by a stride-2 downsampling except after the last; two
residual blocks in the middle; L-1 decoder levels that concatenate the matching encoder output,
apply two residual blocks and upsample by 2 (a transposed convolution); a final conv block and a
1x1 convolution back to A channels. Convolutions have kernel ``kernel_size`` (5), GroupNorm
``n_groups`` (8) groups and Mish. The horizon must be divisible by 2^(L-1).

The 1-D convolutions (`Conv1d`) are one matrix product over the k shifted copies of the input
stacked along channels, with nn.Conv's parameter shapes and initialisers: for horizons of
4-16 steps this beats XLA's convolution lowering (RESULTS.md, "Diffusion policy").
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def sinusoidal_embedding(t, dim: int):
    """[B] step indices -> [B, dim]: ``[sin(t w_i), cos(t w_i)]`` with
    ``w_i = exp(-i log(10000) / (dim/2 - 1))``, i < dim/2 (Chi's `SinusoidalPosEmb`)."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(math.log(10000.0) / max(half - 1, 1)))
    args = jnp.asarray(t, jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step, then Dense(4 dim), Mish, Dense(dim)."""

    dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, t):
        x = sinusoidal_embedding(t, self.dim)
        x = nn.Dense(4 * self.dim, dtype=self.dtype)(x)
        return nn.Dense(self.dim, dtype=self.dtype)(jax.nn.mish(x))


class Conv1d(nn.Module):
    """``y[t] = sum_i x[s t + i - pad_left] W[i] + b`` over [B, T, C] (zero padding), i < k.

    Parameters ``kernel`` [k, C, features] and ``bias`` [features] as nn.Conv's (LeCun-normal,
    zeros); inputs and kernel cast to ``dtype``. ``padding`` (left, right) defaults to k // 2
    on both sides ("same" for odd k at stride 1)."""

    features: int
    kernel_size: int
    stride: int = 1
    padding: tuple[int, int] | None = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        k, s, c = self.kernel_size, self.stride, x.shape[-1]
        w = self.param("kernel", nn.initializers.lecun_normal(), (k, c, self.features)).astype(self.dtype)
        b = self.param("bias", nn.initializers.zeros_init(), (self.features,)).astype(self.dtype)
        x = x.astype(self.dtype)
        left, right = (k // 2, k // 2) if self.padding is None else self.padding
        if k == 1 and left == right == 0:
            return x[:, ::s] @ w[0] + b
        x = jnp.pad(x, ((0, 0), (left, right), (0, 0)))
        n = (x.shape[1] - k) // s + 1
        cols = jnp.concatenate([x[:, i:i + s * (n - 1) + 1:s] for i in range(k)], axis=-1)  # [B, n, k C]
        return cols @ w.reshape(k * c, self.features) + b


class Conv1dBlock(nn.Module):
    """Conv (same padding) -> GroupNorm -> Mish."""

    features: int
    kernel_size: int
    n_groups: int = 8
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = Conv1d(self.features, self.kernel_size, dtype=self.dtype)(x)
        # torch's GroupNorm epsilon; the statistics are reduced in float32 under bfloat16 too.
        x = nn.GroupNorm(num_groups=self.n_groups, epsilon=1e-5, dtype=self.dtype)(x)
        return jax.nn.mish(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (``scale * h + bias`` per channel, from Mish -> Dense of the global
    condition) after the first; a 1x1 convolution on the skip path when the width changes."""

    features: int
    kernel_size: int = 5
    n_groups: int = 8
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, cond):
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, self.dtype)(x)
        film = nn.Dense(2 * self.features, dtype=self.dtype)(jax.nn.mish(cond))
        scale, bias = jnp.split(film[:, None, :], 2, axis=-1)
        h = scale * h + bias
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, self.dtype)(h)
        skip = x if x.shape[-1] == self.features else Conv1d(self.features, 1, dtype=self.dtype)(x)
        return h + skip


class ConditionalUnet1D(nn.Module):
    """Denoiser ``(noisy [B, H, A], timesteps [B], obs [B, n_obs, D]) -> [B, H, A]`` (module
    docstring). ``obs`` is flattened into the global condition; ``train`` is accepted for the
    common denoiser interface (the UNet has no dropout)."""

    action_dim: int
    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, timesteps, obs, train: bool = False):
        b, horizon, _ = x.shape
        levels = len(self.down_dims)
        if horizon % (2 ** (levels - 1)):
            raise ValueError(f"ConditionalUnet1D: horizon {horizon} must be divisible by 2^{levels - 1} "
                             f"for down_dims {tuple(self.down_dims)}")
        for d in self.down_dims:
            if d % self.n_groups:
                raise ValueError(f"ConditionalUnet1D: width {d} in down_dims is not divisible by n_groups={self.n_groups}")
        cond = jnp.concatenate([StepEmbedding(self.step_embed_dim, self.dtype)(timesteps),
                                obs.reshape(b, -1).astype(jnp.float32)], axis=-1)
        block = lambda f: ConditionalResidualBlock1D(f, self.kernel_size, self.n_groups, self.dtype)  # noqa: E731

        h = x.astype(self.dtype)
        skips = []
        for i, d in enumerate(self.down_dims):
            h = block(d)(h, cond)
            h = block(d)(h, cond)
            skips.append(h)
            if i < levels - 1:
                h = Conv1d(d, 3, stride=2, padding=(1, 1), dtype=self.dtype)(h)
        for _ in range(2):
            h = block(self.down_dims[-1])(h, cond)
        for d in reversed(self.down_dims[:-1]):
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = block(d)(h, cond)
            h = block(d)(h, cond)
            # Kernel 4, stride 2: torch's ConvTranspose1d(d, d, 4, 2, padding=1), length x2.
            h = nn.ConvTranspose(d, (4,), strides=(2,), padding=[(2, 2)], dtype=self.dtype)(h)
        h = Conv1dBlock(self.down_dims[0], self.kernel_size, self.n_groups, self.dtype)(h)
        return Conv1d(self.action_dim, 1, dtype=self.dtype)(h)
