"""Noise schedules (betas) for the diffusion policy and its Diffusion-QL fine-tuning (RA-QL).

``betas(kind, num_steps)`` returns float64 numpy arrays, computed exactly as the reference
implementations define them; cast to the training dtype at the call site.

- ``"squaredcos_cap_v2"``: Nichol & Dhariwal's cosine schedule as diffusers builds it,
  ``alpha_bar(t) = cos((t + 0.008) / 1.008 * pi / 2)^2``,
  ``beta_i = min(1 - alpha_bar((i + 1) / N) / alpha_bar(i / N), 0.999)``.
- ``"linear"``: diffusers' default, evenly spaced from 1e-4 to 0.02.
- ``"vp"``: the discretised variance-preserving SDE of Diffusion-QL (``vp_beta_schedule``):
  ``beta_i = 1 - exp(-b_min / N - (b_max - b_min) (2 i - 1) / (2 N^2))`` for i = 1..N with
  b_min = 0.1, b_max = 10: ``1 - beta_i`` is ``exp(-integral of beta(s) ds)`` over step i's
  interval [(i - 1) / N, i / N] of the linear ``beta(s) = b_min + (b_max - b_min) s``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("squaredcos_cap_v2", "linear", "vp")


def _cosine(num_steps: int, max_beta: float = 0.999) -> np.ndarray:
    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
                     for i in range(num_steps)], np.float64)


def _linear(num_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> np.ndarray:
    return np.linspace(beta_start, beta_end, num_steps, dtype=np.float64)


def _vp(num_steps: int, b_min: float = 0.1, b_max: float = 10.0) -> np.ndarray:
    t = np.arange(1, num_steps + 1, dtype=np.float64)
    n = float(num_steps)
    return 1 - np.exp(-b_min / n - 0.5 * (b_max - b_min) * (2 * t - 1) / n ** 2)


def betas(kind: str, num_steps: int) -> np.ndarray:
    """The per-step noise variances beta_1..beta_N of schedule ``kind``, shape [num_steps].

    Raises:
      ValueError: for an unknown ``kind`` (the message lists the known ones) or a
        ``num_steps`` that is not a positive int.
    """
    if isinstance(num_steps, (bool, np.bool_)) or not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    makers = {"squaredcos_cap_v2": _cosine, "linear": _linear, "vp": _vp}
    if kind not in makers:
        raise ValueError(f"unknown beta schedule {kind!r}; known kinds: {', '.join(KINDS)}")
    return makers[kind](int(num_steps))


def alphas_cumprod(betas):
    """alpha_bar_t = prod_{s <= t} (1 - beta_s), the signal fraction after t noising steps
    (numpy in, numpy out; jax in, jax out)."""
    xp = jnp if isinstance(betas, jax.Array) else np
    return xp.cumprod(1 - xp.asarray(betas))
