"""A two-hidden-layer ReLU MLP's forward pass as one Pallas kernel, with its pure-JAX twin.

``y = relu(relu(x W1 + b1) W2 + b2) W3 + b3`` for x [B, in], W1 [in, H],
W2 [H, H], W3 [H, out]: the forward pass the networks of ``networks.MLP``
compute, in one kernel per call instead of XLA's matmul and bias fusions.
Each program of the kernel's grid takes a tile of ``tile`` rows; it
computes the first layer ``chunk`` hidden units at a time and adds each
chunk's product with W2's rows at once, so neither hidden layer leaves the
chip before it is written out for the backward pass. Callers ``vmap`` it
(over runs, over critic members): Pallas adds those axes to the grid.

The backward pass (:func:`mlp` is a ``jax.custom_vjp``) is plain JAX from
the saved hidden layers, the same products autodiff takes of
:func:`mlp_reference`, so gradients agree with the twin to float rounding.

On a GPU the kernel lowers through Triton. Elsewhere it runs in Pallas's
interpret mode (``interpret=True``), which is how the CPU tests check it
against :func:`mlp_reference`; the trainer's CPU path never calls it.
"""
from __future__ import annotations

import functools
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

Layer = Tuple[jax.Array, jax.Array]  # (kernel [in, out], bias [out])
MIN_DOT = 16  # the smallest matmul side a Triton dot takes


def mlp_reference(layers: Sequence[Layer], x: jax.Array) -> jax.Array:
    """The twin: the same MLP in plain JAX. layers: 3 (W, b) pairs; x [B, in] -> [B, out]."""
    (w1, b1), (w2, b2), (w3, b3) = layers
    h1 = jax.nn.relu(x @ w1 + b1)
    h2 = jax.nn.relu(h1 @ w2 + b2)
    return h2 @ w3 + b3


def _pad_to(n: int) -> int:
    """``n`` rounded up to a power of two, at least :data:`MIN_DOT`."""
    return max(MIN_DOT, 1 << (n - 1).bit_length())


def _kernel(x_ref, w1_ref, b1_ref, w2_ref, b2_ref, w3_ref, b3_ref, y_ref, h1_ref, h2_ref, *, chunk):
    """One row tile: h1 by column chunks, each folded into h2's accumulator at once."""
    x = x_ref[...]
    tile, hidden = h2_ref.shape
    acc = jnp.zeros((tile, hidden), jnp.float32)
    for c in range(hidden // chunk):  # static: unrolled in the kernel
        cols = pl.ds(c * chunk, chunk)
        h1 = jnp.maximum(jnp.dot(x, w1_ref[:, cols]) + b1_ref[cols][None, :], 0.0)
        h1_ref[:, cols] = h1
        acc += jnp.dot(h1, w2_ref[cols, :])
    h2 = jnp.maximum(acc + b2_ref[...][None, :], 0.0)
    h2_ref[...] = h2
    y_ref[...] = jnp.dot(h2, w3_ref[...]) + b3_ref[...][None, :]


def _forward(layers: Sequence[Layer], x: jax.Array, tile: int, chunk: int, interpret: bool,
             num_warps: Optional[int] = None):
    """(y [B, out], h1 [B, H], h2 [B, H]) from the kernel (inputs padded to Triton's sides)."""
    (w1, b1), (w2, b2), (w3, b3) = layers
    rows, n_in = x.shape
    hidden, n_out = w2.shape[0], w3.shape[1]
    pin, pout = _pad_to(n_in), _pad_to(n_out)
    x = jnp.pad(x, ((0, 0), (0, pin - n_in)))
    w1 = jnp.pad(w1, ((0, pin - n_in), (0, 0)))
    w3, b3 = jnp.pad(w3, ((0, 0), (0, pout - n_out))), jnp.pad(b3, (0, pout - n_out))
    whole = lambda *shape: pl.BlockSpec(shape, lambda i: (0,) * len(shape))  # noqa: E731
    rows_of = lambda cols: pl.BlockSpec((tile, cols), lambda i: (i, 0))  # noqa: E731
    out_shape = [jax.ShapeDtypeStruct((rows, pout), jnp.float32),
                 jax.ShapeDtypeStruct((rows, hidden), jnp.float32),
                 jax.ShapeDtypeStruct((rows, hidden), jnp.float32)]
    y, h1, h2 = pl.pallas_call(
        functools.partial(_kernel, chunk=chunk), out_shape=out_shape, grid=(rows // tile,),
        in_specs=[rows_of(pin), whole(pin, hidden), whole(hidden), whole(hidden, hidden),
                  whole(hidden), whole(hidden, pout), whole(pout)],
        out_specs=[rows_of(pout), rows_of(hidden), rows_of(hidden)],
        interpret=interpret, **_compiler(num_warps, interpret))(x, w1, b1, w2, b2, w3, b3)
    return y[:, :n_out], h1, h2


def _compiler(num_warps: Optional[int], interpret: bool) -> dict:
    """pallas_call's Triton options: ``num_warps`` per program if given (not in interpret mode)."""
    if num_warps is None or interpret:
        return {}
    from jax.experimental.pallas import triton as plgpu
    return dict(compiler_params=plgpu.CompilerParams(num_warps=num_warps))


def fits(hidden: Sequence[int], dtype, x: jax.Array, tile: int = 64, chunk: int = 64) -> bool:
    """Whether an MLP of ``hidden`` sizes in ``dtype`` on x [..., in] takes the kernel's shapes."""
    rows = 1
    for d in x.shape[:-1]:
        rows *= d
    h = tuple(hidden)
    return (len(h) == 2 and h[0] == h[1] and h[0] % chunk == 0 and not h[0] & (h[0] - 1)
            and jnp.dtype(dtype) == jnp.float32 and x.dtype == jnp.float32 and rows % tile == 0)


def check_shapes(layers: Sequence[Layer], x: jax.Array, tile: int, chunk: int) -> None:
    """ValueError unless the kernel takes these shapes: 3 layers, float32, rows a
    multiple of ``tile``, the hidden width a power of two and a multiple of ``chunk``."""
    if len(layers) != 3:
        raise ValueError(f"the fused MLP has two hidden layers (3 dense layers), got {len(layers)}")
    hidden = layers[1][0].shape[0]
    if x.ndim != 2 or x.dtype != jnp.float32:
        raise ValueError(f"x must be float32 [rows, in], got {x.dtype} {x.shape}")
    if x.shape[0] % tile or hidden % chunk or hidden & (hidden - 1) or layers[1][0].shape != (hidden, hidden):
        raise ValueError(f"the fused MLP needs rows % {tile} == 0 and a square power-of-two hidden "
                         f"layer divisible by {chunk}; got rows {x.shape[0]}, layer 2 {layers[1][0].shape}")


def mlp(layers: Sequence[Layer], x: jax.Array, tile: int = 64, chunk: int = 64,
        interpret: bool = False, num_warps: Optional[int] = None) -> jax.Array:
    """The fused forward: layers 3 (W, b) pairs, x [B, in] float32 -> [B, out] float32.

    Same function as :func:`mlp_reference`; ``tile`` rows per kernel program,
    ``chunk`` hidden units per step of the first layer (see the module
    docstring); ``interpret``: Pallas's interpret mode (any backend);
    ``num_warps``: Triton warps per program (None: Pallas's default). Differentiable (its backward pass is :func:`_mlp_bwd`).
    """
    layers = tuple((w, b) for w, b in layers)
    check_shapes(layers, x, tile, chunk)
    return _mlp(layers, x, tile, chunk, interpret, num_warps)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _mlp(layers, x, tile, chunk, interpret, num_warps):
    return _forward(layers, x, tile, chunk, interpret, num_warps)[0]


def _mlp_fwd(layers, x, tile, chunk, interpret, num_warps):
    y, h1, h2 = _forward(layers, x, tile, chunk, interpret, num_warps)
    return y, (layers, x, h1, h2)


def _mlp_bwd(tile, chunk, interpret, num_warps, res, dy):
    """Autodiff's products of the twin, from the saved post-ReLU hidden layers."""
    ((w1, _), (w2, _), (w3, _)), x, h1, h2 = res
    dh2 = (dy @ w3.T) * (h2 > 0)
    dh1 = (dh2 @ w2.T) * (h1 > 0)
    grads = ((x.T @ dh1, dh1.sum(0)), (h1.T @ dh2, dh2.sum(0)), (h2.T @ dy, dy.sum(0)))
    return grads, dh1 @ w1.T


_mlp.defvjp(_mlp_fwd, _mlp_bwd)
