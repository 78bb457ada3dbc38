"""How a GPU training step stores its parameters: small tensors packed into one vector, two
backbones of one design stacked tensor by tensor.

A training step on a GPU at small batch is bound by per-tensor work outside the matrix
products: the optimizer touches ~200 tensors per model, each its own kernels.  `PackedLayout`
keeps the small tensors (biases, norms, embeddings, heads: most of the tensors, a few percent
of the parameters) in one vector, so their optimizer work is one kernel, while the large
matrices stay separate tensors (no concatenate of their gradients, no slicing).
`PairedLayout` keeps the stage and subtask backbones stacked [2, ...], as the fused step (one
vmapped computation for both) reads them, so no step stacks parameters or splits gradients.

Checkpoints hold the ordinary per-tensor tree (`as_tree_layout`), so a model trained on a GPU
labels on a CPU and back.  Layouts are hashable and equal for equal parameter structures, so
learners created twice with the same model share compiled functions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


PACK_BELOW = 1 << 20  # elements: PackedLayout's default bound for a "small" tensor


@dataclasses.dataclass(frozen=True)
class PackedLayout:
    """Stored as {"large": (tensors of `threshold` elements or more, unchanged), "small": one
    vector of the rest}, in tree order.  The vector has the small tensors' one dtype."""

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    small: tuple[bool, ...]  # per leaf: packed into the vector
    dtype: str  # of the vector

    @classmethod
    def of(cls, tree, threshold: int | None = None) -> "PackedLayout":
        """`threshold` (default `PACK_BELOW`, read at the call): the size of a large tensor."""
        threshold = PACK_BELOW if threshold is None else threshold
        leaves, treedef = jax.tree.flatten(tree)
        shapes = tuple(tuple(int(d) for d in np.shape(x)) for x in leaves)
        small = tuple(int(np.prod(s)) < threshold for s in shapes)
        dtypes = sorted({str(jnp.asarray(x).dtype) for x, s in zip(leaves, small) if s})
        if len(dtypes) > 1:
            raise ValueError(f"packed small parameters need one dtype, got {dtypes}")
        return cls(treedef, shapes, small, dtypes[0] if dtypes else "float32")

    @property
    def small_size(self) -> int:
        return int(sum(int(np.prod(s)) for s, p in zip(self.shapes, self.small) if p))

    def ravel(self, tree, dtype=None) -> dict:
        """The stored form of `tree`: its large tensors unchanged, the small ones in a vector of
        `dtype` (default: the parameters')."""
        leaves, treedef = jax.tree.flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"parameter tree does not match the packed layout: got {treedef}, expected {self.treedef}")
        dtype = self.dtype if dtype is None else dtype
        small = [jnp.ravel(jnp.asarray(x, dtype)) for x, p in zip(leaves, self.small) if p]
        return {"large": tuple(jnp.asarray(x) for x, p in zip(leaves, self.small) if not p),
                "small": jnp.concatenate(small) if small else jnp.zeros((0,), dtype)}

    def is_stored(self, x) -> bool:
        if not (isinstance(x, dict) and set(x) == {"large", "small"} and isinstance(x["large"], tuple)):
            return False
        large = [s for s, p in zip(self.shapes, self.small) if not p]
        return (len(x["large"]) == len(large) and hasattr(x["small"], "shape")
                and tuple(x["small"].shape) == (self.small_size,)
                and all(hasattr(a, "shape") and tuple(a.shape) == s for a, s in zip(x["large"], large)))

    def unravel(self, stored):
        if not self.is_stored(stored):
            raise ValueError("stored parameters do not match the packed layout: expected {'large': "
                             f"{sum(not p for p in self.small)} tensors, 'small': ({self.small_size},)}}")
        sizes = [int(np.prod(s)) for s, p in zip(self.shapes, self.small) if p]
        parts = iter(jnp.split(stored["small"], np.cumsum(sizes)[:-1]) if sizes else [])
        large = iter(stored["large"])
        leaves = [next(parts).reshape(s) if p else next(large) for s, p in zip(self.shapes, self.small)]
        return jax.tree.unflatten(self.treedef, leaves)


@dataclasses.dataclass(frozen=True)
class PairedLayout:
    """Storage of {a: A, b: B} in which A[key] and B[key] (two sub-models of one design: the stage
    and subtask backbones) are kept stacked, tensor by tensor, as one [2, ...] tree, packed
    (`inner`).  `ravel` and `unravel` take and give the ordinary {a: A, b: B} tree."""

    treedef: Any  # of the ordinary tree
    names: tuple[str, str]
    key: str
    inner: PackedLayout

    @classmethod
    def of(cls, tree, names: tuple[str, str], key: str) -> "PairedLayout":
        return cls(jax.tree.structure(tree), tuple(names), key, PackedLayout.of(cls._pair(tree, names, key)))

    @staticmethod
    def _pair(tree, names, key):
        a, b = dict(tree[names[0]]), dict(tree[names[1]])
        pa, pb = a.pop(key), b.pop(key)
        if jax.tree.structure(pa) != jax.tree.structure(pb):
            raise ValueError(f"{names[0]}[{key!r}] and {names[1]}[{key!r}] differ in structure; "
                             "a paired layout needs two sub-models of one design")
        return {"pair": jax.tree.map(lambda x, y: jnp.stack([jnp.asarray(x), jnp.asarray(y)]), pa, pb),
                names[0]: a, names[1]: b}

    def ravel(self, tree, dtype=None):
        """The stored form of the ordinary tree; `dtype` of the packed vector (default: the
        parameters')."""
        if jax.tree.structure(tree) != self.treedef:
            raise ValueError(f"parameter tree does not match the paired layout: got {jax.tree.structure(tree)}, "
                             f"expected {self.treedef}")
        return self.inner.ravel(self._pair(tree, self.names, self.key), dtype)

    def unravel_pair(self, stored):
        """(the ordinary tree without `key` in either sub-model, the stacked [2, ...] `key` tree)."""
        paired = self.inner.unravel(stored)
        return {n: paired[n] for n in self.names}, paired["pair"]

    def unravel(self, stored):
        rest, pair = self.unravel_pair(stored)
        return {n: {**rest[n], self.key: jax.tree.map(lambda x: x[i], pair)} for i, n in enumerate(self.names)}

    def is_stored(self, x) -> bool:
        return self.inner.is_stored(x)


def _packed(layout) -> PackedLayout | None:
    return layout.inner if isinstance(layout, PairedLayout) else layout


def large_in(stored, layout, dtype, copy=None):
    """Packed `stored` parameters with their large matrices in `dtype` (`copy`: those already
    cast, see `compute_copy`); unchanged without a dtype.

    Differentiating the loss at this view gives the matrices' gradients in `dtype`.  They are
    cast to the compute dtype inside the step anyway, so the forward pass is unchanged, and the
    float32 gradient of a matrix used in bfloat16 is the upcast of the bfloat16 one: the values
    are the same.  What it changes is where the cast happens: outside the differentiated
    function, so that a step can take it ready-made (`compute_copy`)."""
    if dtype is None:
        return stored
    large = copy if copy is not None else compute_copy(stored, layout, dtype)
    return {"large": tuple(large), "small": stored["small"]}


def compute_copy(stored, layout, dtype):
    """A packed layout's matrices cast to `dtype`, kept between steps: the optimizer writes them
    in the kernel that updates the float32 ones, so no step reads the float32 matrices only to
    cast them.  None without a dtype (nothing to keep)."""
    if dtype is None:
        return None
    if _packed(layout) is None:
        raise ValueError("a compute copy needs packed parameters (PackedLayout or PairedLayout)")
    return tuple(x.astype(dtype) for x in stored["large"])


def store(params, pair: tuple[tuple[str, str], str] | None = None):
    """(stored parameters, layout): `params` with their small tensors in one vector
    (`PackedLayout`); `pair` = ((a, b), key) also keeps params[a][key] and params[b][key]
    stacked (`PairedLayout`)."""
    layout = PairedLayout.of(params, *pair) if pair is not None else PackedLayout.of(params)
    return layout.ravel(params), layout


def param_tree(params, layout: PackedLayout | PairedLayout | None):
    """The parameter pytree of stored `params` (per tensor already when `layout` is None)."""
    return params if layout is None else layout.unravel(params)


def as_tree_layout(learner):
    """`learner` with its parameters and optimizer moments as per-tensor pytrees.

    The checkpoint layout: a checkpoint reads back the same whichever layout trained it (packed
    on a GPU, per tensor on the CPU)."""
    layout = getattr(learner, "layout", None)
    if layout is None:
        return learner
    opt_state = jax.tree.map(lambda x: layout.unravel(x) if layout.is_stored(x) else x, learner.opt_state,
                             is_leaf=layout.is_stored)
    # A kept compute-dtype copy is derived from the parameters: not saved, made again by as_layout.
    copy = {"compute_copy": None} if getattr(learner, "compute_copy", None) is not None else {}
    if getattr(learner, "ema_params", None) is not None:
        copy["ema_params"] = layout.unravel(learner.ema_params)
    return learner.replace(params=layout.unravel(learner.params), opt_state=opt_state, layout=None, **copy)


def _one_dtype(tree):
    """The dtype of all of `tree`'s leaves, or None when they have several."""
    dtypes = {jnp.asarray(x).dtype for x in jax.tree.leaves(tree)}
    return dtypes.pop() if len(dtypes) == 1 else None


def as_layout(learner, layout: PackedLayout | PairedLayout | None):
    """A per-tensor `learner` (as `as_tree_layout` gives) stored in `layout` (None: unchanged)."""
    if layout is None:
        return learner
    if getattr(learner, "layout", None) is not None:
        raise ValueError("as_layout expects a per-tensor learner (see as_tree_layout)")
    is_params = lambda x: jax.tree.structure(x) == layout.treedef  # noqa: E731
    # A moment keeps its own dtype in its vector: Adam's first moment is bfloat16 where the model
    # computes in bfloat16, and a float32 vector would change the resumed run's arithmetic.
    opt_state = jax.tree.map(lambda x: layout.ravel(x, _one_dtype(x)) if is_params(x) else x, learner.opt_state,
                             is_leaf=is_params)
    stored = learner.replace(params=layout.ravel(learner.params), opt_state=opt_state, layout=layout)
    if getattr(learner, "ema_params", None) is not None:
        stored = stored.replace(ema_params=layout.ravel(learner.ema_params))
    if getattr(learner, "grad_dtype", None) is not None:
        stored = stored.replace(compute_copy=compute_copy(stored.params, layout, stored.grad_dtype))
    return stored
