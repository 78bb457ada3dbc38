"""Image augmentation of training windows, inside the jitted step.

`random_shift` is DrQ's pad-and-crop (Kostrikov et al., 2020): each camera of each window is
padded by `pad` pixels (edge pixels repeated) and cropped back at a random offset, the same
offset for every slot of the window, so motion between slots is not changed by the shift.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def random_shift(frames: jax.Array, key: jax.Array, pad: int) -> jax.Array:
    """Frames [B, W, C, H, W', 3] shifted by up to `pad` pixels in each direction, one draw
    per window and camera; `pad` 0 returns them unchanged."""
    if pad <= 0:
        return frames
    b, w, c, h, wd, ch = frames.shape
    padded = jnp.pad(frames, ((0, 0), (0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (b, c, 2), 0, 2 * pad + 1)

    def crop(clip, offset):  # clip [W, H + 2 pad, W' + 2 pad, 3] of one window and camera
        return jax.lax.dynamic_slice(clip, (0, offset[0], offset[1], 0), (w, h, wd, ch))

    per_camera = jax.vmap(jax.vmap(crop, in_axes=(1, 0), out_axes=1), in_axes=(0, 0))
    return per_camera(padded, offsets)
