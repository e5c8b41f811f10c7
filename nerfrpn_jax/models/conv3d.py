"""3D convolution on NDHWC grids with a choice of lowering, as a function and a Flax module.

Layout: inputs ``(B, W, L, H, C)`` (batch, the grid's x/y/z axes in voxels, channels);
kernels ``(kd, kh, kw, C_in, C_out)`` exactly like ``flax.linen.Conv`` so parameter trees
and counts match. The three spatial axes are called d, h, w below (d = the grid's W axis).

Lowerings (all compute the same cross-correlation, all differentiable):

* ``"lax"``: ``lax.conv_general_dilated`` in 3D. The only choice off the CPU.
* ``"conv2d"``: ``kd`` 2D convolutions. For depth offset ``i`` the (strided) slice
  ``x[:, i::s_d]`` is folded into the batch, convolved over (h, w) with ``kernel[i]``, and
  the ``kd`` results are summed. Works for every stride and padding.
* ``"im2col"``: the (h, w) patches of the grid are gathered into the channel axis
  (``kh * kw * C_in`` wide), then ``kd`` matrix products with ``kernel[i]`` reshaped to
  ``(kh * kw * C_in, C_out)`` are summed. f32 operands.
* ``"im2col_bf16"``: the same with bfloat16 operands and float32 accumulation
  (``preferred_element_type=float32``). XLA's CPU bf16 *dot* runs on the AMX units
  (~860 GFLOP/s measured against ~237 for f32), its bf16 *convolution* does not. The
  backward pass casts the cotangent to bf16 too, so gradients are mixed precision as well
  (relative error ~1e-2 against f32, measured in experiments/bench_models.py).
  Mixed precision is never chosen unless asked for: ``lowering="im2col_bf16"``, or
  ``"auto"`` together with ``mixed_precision=True``.
* ``"auto"``: `choose_lowering` picks per call from the shape, see its docstring.

Padding is ``"SAME"`` / ``"VALID"`` (as in lax), an int ``p`` (``p`` on both sides of every
axis), or an explicit ``((lo, hi),) * 3``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

LOWERINGS = ("auto", "lax", "conv2d", "im2col", "im2col_bf16")

PaddingLike = Union[str, int, Sequence[Sequence[int]]]

_DIMS_3D = ("NDHWC", "DHWIO", "NDHWC")
_DIMS_2D = ("NHWC", "HWIO", "NHWC")


def _triple(value: int | Sequence[int], name: str) -> tuple[int, int, int]:
    if isinstance(value, int):
        return (value,) * 3
    value = tuple(int(v) for v in value)
    if len(value) != 3:
        raise ValueError(f"{name}: expected an int or 3 ints, found {value}")
    return value


def resolve_padding(
    padding: PaddingLike,
    spatial_shape: Sequence[int],
    kernel_size: Sequence[int],
    strides: Sequence[int],
) -> tuple[tuple[int, int], ...]:
    """Explicit ``((lo, hi),) * 3`` padding in voxels for a padding spec (see module doc)."""
    if isinstance(padding, str):
        if padding.upper() not in ("SAME", "VALID"):
            raise ValueError(f"padding: expected 'SAME', 'VALID', an int or pairs, found {padding!r}")
        return tuple(
            (int(lo), int(hi))
            for lo, hi in lax.padtype_to_pads(spatial_shape, kernel_size, strides, padding.upper())
        )
    if isinstance(padding, int):
        return ((padding, padding),) * 3
    pads = tuple(tuple(int(p) for p in pair) for pair in padding)
    if len(pads) != 3 or any(len(p) != 2 for p in pads):
        raise ValueError(f"padding: expected 3 (lo, hi) pairs, found {padding!r}")
    return pads


def choose_lowering(
    in_channels: int,
    kernel_size: Sequence[int],
    strides: Sequence[int],
    *,
    mixed_precision: bool = False,
    backend: str | None = None,
) -> str:
    """The lowering ``"auto"`` uses for one convolution.

    Rule (from the forward + backward timings in experiments/bench_models.py and
    /work/shared/perf-notes.md, 2-core Xeon with AMX, jax 0.10.2):

    * off the CPU: ``"lax"`` (cuDNN & co. are better than any rewrite);
    * ``mixed_precision`` and ``C_in >= 32``: ``"im2col_bf16"`` (AMX dots);
    * f32, stride 1 and ``C_in < 256``: ``"conv2d"`` (XLA's CPU 2D convolution is much
      faster than its 3D one at small channel counts);
    * otherwise ``"lax"``.
    """
    backend = backend or jax.default_backend()
    if backend != "cpu":
        return "lax"
    if mixed_precision and in_channels >= 32:
        return "im2col_bf16"
    if tuple(strides) == (1, 1, 1) and in_channels < 256:
        return "conv2d"
    return "lax"


def _out_size(n: int, k: int, s: int) -> int:
    return (n - k) // s + 1


def _valid_conv2d(xp, kernel, strides):
    """``kd`` 2D convolutions over (h, w) with the (strided) depth slices folded into the batch."""
    kd = kernel.shape[0]
    b, d, h, w, c = xp.shape
    d_out = _out_size(d, kd, strides[0])
    y = None
    for i in range(kd):
        xs = lax.slice_in_dim(xp, i, i + strides[0] * (d_out - 1) + 1, stride=strides[0], axis=1)
        z = lax.conv_general_dilated(xs.reshape(b * d_out, h, w, c), kernel[i], strides[1:],
                                     "VALID", dimension_numbers=_DIMS_2D)
        y = z if y is None else y + z
    return y.reshape(b, d_out, *y.shape[1:])


def _patches_hw(xp, kh, kw, strides_hw, out_hw):
    """(h, w) patches of ``xp (B, D, H, W, C)``: ``(B, D, h_out, w_out, kh * kw * C)``, (j, l, c) order."""
    b, d, _, _, c = xp.shape
    (sh, sw), (h_out, w_out) = strides_hw, out_hw
    cols = [
        lax.slice(xp, (0, 0, j, l, 0), (b, d, j + sh * (h_out - 1) + 1, l + sw * (w_out - 1) + 1, c),
                  (1, 1, sh, sw, 1))
        for j in range(kh) for l in range(kw)
    ]
    return cols[0] if len(cols) == 1 else jnp.concatenate(cols, axis=-1)


def _valid_im2col(xp, kernel, strides):
    """(h, w) patches, then one dot per depth offset, summed; f32 accumulation."""
    kd, kh, kw, c_in, c_out = kernel.shape
    d_out, h_out, w_out = (_out_size(n, k, s) for n, k, s in zip(xp.shape[1:4], kernel.shape[:3], strides))
    patches = _patches_hw(xp, kh, kw, strides[1:], (h_out, w_out))
    kernel = kernel.reshape(kd, kh * kw * c_in, c_out)
    y = None
    for i in range(kd):
        p = lax.slice_in_dim(patches, i, i + strides[0] * (d_out - 1) + 1, stride=strides[0], axis=1)
        z = lax.dot_general(p, kernel[i], (((4,), (0,)), ((), ())), preferred_element_type=jnp.float32)
        y = z if y is None else y + z
    return y


def _kernel_grad_dots(xp, g, kernel_shape, strides):
    """d(loss)/d(kernel) of a VALID conv as dots of (h, w) patches with the cotangent ``g``."""
    kd, kh, kw, c_in, c_out = kernel_shape
    d_out, h_out, w_out = g.shape[1:4]
    patches = _patches_hw(xp, kh, kw, strides[1:], (h_out, w_out))
    grads = []
    for i in range(kd):
        p = lax.slice_in_dim(patches, i, i + strides[0] * (d_out - 1) + 1, stride=strides[0], axis=1)
        grads.append(lax.dot_general(p, g, (((0, 1, 2, 3), (0, 1, 2, 3)), ((), ())),
                                     preferred_element_type=jnp.float32))
    return jnp.stack(grads).reshape(kernel_shape)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_im2col(x, kernel, strides, pads, lowering):
    """Convolution by an im2col lowering whose backward pass uses im2col too.

    The input gradient is the VALID convolution of the dilated, padded cotangent with the
    flipped, in/out-swapped kernel (same lowering); the kernel gradient is dots of (h, w)
    patches of the input with the cotangent. Only ``x`` and ``kernel`` are saved for the
    backward pass (bf16 copies for ``"im2col_bf16"``), never the 9x larger patches.
    """
    return _conv_im2col_fwd(x, kernel, strides, pads, lowering)[0]


def _operands(x, kernel, lowering):
    if lowering == "im2col_bf16":
        return x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
    return x, kernel


def _conv_im2col_fwd(x, kernel, strides, pads, lowering):
    xo, ko = _operands(x, kernel, lowering)
    y = _valid_im2col(jnp.pad(xo, ((0, 0), *pads, (0, 0))), ko, strides)
    out_dtype = jnp.result_type(x.dtype, kernel.dtype)
    # zero-size arrays carry the primal dtypes to the backward pass
    return y.astype(out_dtype), (xo, ko, jnp.zeros((0,), x.dtype), jnp.zeros((0,), kernel.dtype))


def _conv_im2col_bwd(strides, pads, lowering, res, g):
    xo, ko, x_tag, k_tag = res
    g = g.astype(xo.dtype)
    ksize = ko.shape[:3]
    # Input gradient: dilate g by the strides, pad by K - 1 (+ the rows the forward's floor dropped).
    padded = [n + lo + hi for n, (lo, hi) in zip(xo.shape[1:4], pads)]
    extra = [n - (o - 1) * s - k for n, o, s, k in zip(padded, g.shape[1:4], strides, ksize)]
    g_dil = lax.pad(g, jnp.zeros((), g.dtype),
                    [(0, 0, 0)] + [(k - 1, k - 1 + e, s - 1) for k, e, s in zip(ksize, extra, strides)]
                    + [(0, 0, 0)])
    k_flip = jnp.swapaxes(ko[::-1, ::-1, ::-1], 3, 4)
    dxp = _valid_im2col(g_dil, k_flip, (1, 1, 1))
    dx = lax.slice(dxp, (0, pads[0][0], pads[1][0], pads[2][0], 0),
                   (dxp.shape[0], pads[0][0] + xo.shape[1], pads[1][0] + xo.shape[2],
                    pads[2][0] + xo.shape[3], dxp.shape[4]))
    dk = _kernel_grad_dots(jnp.pad(xo, ((0, 0), *pads, (0, 0))), g, ko.shape, strides)
    return dx.astype(x_tag.dtype), dk.astype(k_tag.dtype)


_conv_im2col.defvjp(_conv_im2col_fwd, _conv_im2col_bwd)


def conv3d(
    x: jax.Array,
    kernel: jax.Array,
    strides: int | Sequence[int] = (1, 1, 1),
    padding: PaddingLike = "SAME",
    lowering: str = "auto",
    *,
    mixed_precision: bool = False,
) -> jax.Array:
    """3D cross-correlation of ``x (B, D, H, W, C_in)`` with ``kernel (kd, kh, kw, C_in, C_out)``.

    Returns ``(B, D', H', W', C_out)`` with ``D' = (D + pad_lo + pad_hi - kd) // s_d + 1``
    etc. (``"SAME"``: ``D' = ceil(D / s_d)``), in the result dtype of ``x`` and ``kernel``
    (float32 for the bf16 lowering's f32 inputs).

    Raises:
      ValueError: wrong ranks, channel mismatch, unknown lowering or padding, or a grid
        smaller than the (padded) kernel.
    """
    if x.ndim != 5 or kernel.ndim != 5:
        raise ValueError(f"conv3d: expected x (B, D, H, W, C) and kernel (kd, kh, kw, C_in, C_out), "
                         f"found {x.shape} and {kernel.shape}")
    if x.shape[-1] != kernel.shape[3]:
        raise ValueError(f"conv3d: x has {x.shape[-1]} channels, kernel expects {kernel.shape[3]}")
    if lowering not in LOWERINGS:
        raise ValueError(f"conv3d: lowering must be one of {LOWERINGS}, found {lowering!r}")
    strides = _triple(strides, "strides")
    ksize = tuple(kernel.shape[:3])
    pads = resolve_padding(padding, x.shape[1:4], ksize, strides)
    for n, k, (lo, hi), axis in zip(x.shape[1:4], ksize, pads, "DHW"):
        if n + lo + hi < k:
            raise ValueError(f"conv3d: axis {axis} has {n} voxels (+{lo}+{hi} padding), "
                             f"smaller than the kernel size {k}")
    if lowering == "auto":
        lowering = choose_lowering(x.shape[-1], ksize, strides, mixed_precision=mixed_precision)
    if lowering == "lax":
        return lax.conv_general_dilated(x, kernel, strides, pads, dimension_numbers=_DIMS_3D)
    if lowering == "conv2d":  # plain autodiff: XLA's 2D conv backward is fast at few channels
        return _valid_conv2d(jnp.pad(x, ((0, 0), *pads, (0, 0))), kernel, strides)
    return _conv_im2col(x, kernel, strides, pads, lowering)


class Conv3D(nn.Module):
    """A 3D convolution layer on ``(B, W, L, H, C)`` grids, parameter-compatible with ``nn.Conv``.

    Params: ``kernel (kd, kh, kw, C_in, features)`` and, if ``use_bias``, ``bias (features,)``.

    Attributes:
      features: output channels.
      kernel_size, strides: an int or 3 ints (voxels).
      padding: ``"SAME"``, ``"VALID"``, an int or explicit ``((lo, hi),) * 3``.
      use_bias: add a learned per-channel bias.
      lowering: one of `LOWERINGS` (see the module docstring).
      mixed_precision: let ``"auto"`` use bf16-operand dots (f32 accumulation). Off by default.
      dtype: computation dtype (None: inferred from input and params); param_dtype: params.
    """

    features: int
    kernel_size: int | Sequence[int] = (3, 3, 3)
    strides: int | Sequence[int] = (1, 1, 1)
    padding: PaddingLike = "SAME"
    use_bias: bool = True
    lowering: str = "auto"
    mixed_precision: bool = False
    dtype: Any = None
    param_dtype: Any = jnp.float32
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if x.ndim != 5:
            raise ValueError(f"Conv3D: expected input (B, W, L, H, C), found shape {x.shape}")
        ksize = _triple(self.kernel_size, "kernel_size")
        kernel = self.param("kernel", self.kernel_init, ksize + (x.shape[-1], self.features),
                            self.param_dtype)
        bias = (self.param("bias", self.bias_init, (self.features,), self.param_dtype)
                if self.use_bias else None)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        y = conv3d(x, kernel, self.strides, self.padding, self.lowering,
                   mixed_precision=self.mixed_precision)
        if bias is not None:
            y = y + bias.reshape((1,) * (y.ndim - 1) + (-1,))
        return y
