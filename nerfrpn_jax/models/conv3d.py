"""3D convolution on NDHWC grids with a choice of lowering, as a function and a Flax module.

Layout: inputs ``(B, W, L, H, C)`` (batch, the grid's x/y/z axes in voxels, channels);
kernels ``(kd, kh, kw, C_in, C_out)`` exactly like ``flax.linen.Conv`` so parameter trees
and counts match. The three spatial axes are called d, h, w below (d = the grid's W axis).

Lowerings (all compute the same cross-correlation, all differentiable):

* ``"lax"``: ``lax.conv_general_dilated`` in 3D. The only choice off the CPU.
* ``"conv2d"``: ``kd`` 2D convolutions. For depth offset ``i`` the (strided) slice
  ``x[:, i::s_d]`` is folded into the batch, convolved over (h, w) with ``kernel[i]``, and
  the ``kd`` results are summed. Works for every stride and padding.
* ``"im2col"``: the ``kw`` taps along the last spatial axis are gathered into the channel
  axis (``kw * C_in`` wide), then ``kd * kh`` matrix products with ``kernel[i, j]`` reshaped
  to ``(kw * C_in, C_out)`` over the shifted rows are summed. f32 operands. (Gathering all
  9 or 27 taps costs more than it saves: XLA's CPU concatenation is slow.)
* ``"im2col_bf16"``: the same with bfloat16 operands and float32 accumulation
  (``preferred_element_type=float32``). XLA's CPU bf16 *dot* runs on the AMX units
  (~860 GFLOP/s measured against ~237 for f32), its bf16 *convolution* does not. The
  backward pass casts the cotangent to bf16 too, so gradients are mixed precision as well
  (relative error ~1e-2 against f32, measured in experiments/bench_models.py).
  Mixed precision is never chosen unless asked for: ``lowering="im2col_bf16"``, or
  ``"auto"`` together with ``mixed_precision=True``.
* ``"tapsum"``: for few output channels. One matrix product of the padded input with all
  ``kd * kh * kw`` kernel taps side by side (``C_in -> taps * C_out``), then the taps'
  outputs, each shifted by its offset, are summed. The product has a GEMM-friendly shape
  where the others have ``N = C_out`` (1 or 8 for the FCOS output convs: 2-3 GFLOP/s);
  its intermediate is ``taps * C_out`` channels per padded voxel. f32; its own backward.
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
import numpy as np
from jax import lax

LOWERINGS = ("auto", "lax", "conv2d", "im2col", "im2col_bf16", "tapsum")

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
    out_channels: int,
    kernel_size: Sequence[int],
    strides: Sequence[int],
    *,
    mixed_precision: bool = False,
    backend: str | None = None,
) -> str:
    """The lowering ``"auto"`` uses for one convolution.

    Rule, from the forward and forward + backward timings of experiments/bench_models.py
    (2-core Xeon with AMX, jax 0.10.2; results/bench_models.json) and perf-notes:

    * off the CPU: ``"lax"`` (cuDNN & co. beat any rewrite);
    * ``C_out <= 16``, ``C_in >= 2 C_out``, stride 1 and a kernel of 2 to 27 taps: ``"tapsum"``
      (the others run at a few GFLOP/s there). Its intermediate has ``taps * C_out`` channels:
      for a 7^3 stem (343 taps) or few input channels it is far slower than ``"conv2d"``
      (measured fwd + bwd, batch 2: 4 -> 8 channels 7^3 stride 2 at 64x64x32, 32.5 s against
      0.19 s; 8 -> 8 3^3 at 16x16x8, 7.7 ms against 2.8 ms; 32 -> 1 3^3, 2.6 ms against 8.4 ms);
    * a 1^3 kernel: a plain dot, ``"im2col"`` (bf16: ``"im2col_bf16"``);
    * ``mixed_precision`` and ``C_in >= 64``: ``"im2col_bf16"`` (AMX dots, 2-3x lax);
    * ``C_in < 64``, or stride 1 and ``C_in < 256``: ``"conv2d"`` (XLA's CPU 2D conv is 2-5x
      its 3D one at few channels, the 7^3 stride-2 stem included);
    * otherwise ``"lax"``.
    """
    backend = backend or jax.default_backend()
    if backend != "cpu":
        return "lax"
    one = tuple(kernel_size) == (1, 1, 1)
    taps = int(np.prod(kernel_size))
    if (out_channels <= 16 and in_channels >= 2 * out_channels and 1 < taps <= 27
            and tuple(strides) == (1, 1, 1)):
        return "tapsum"
    if one or (mixed_precision and in_channels >= 64):
        return "im2col_bf16" if mixed_precision else "im2col"
    if in_channels < 64 or (tuple(strides) == (1, 1, 1) and in_channels < 256):
        return "conv2d"
    return "lax"


def _out_size(n: int, k: int, s: int) -> int:
    return (n - k) // s + 1


def tie_to(x: jax.Array, cotangent: jax.Array) -> jax.Array:
    """``x + 0 * cotangent[0]``: the same values, computable only once ``cotangent`` exists.

    XLA:CPU's scheduler is not memory-aware and drops optimisation barriers: work in a
    backward pass that needs only forward values (patch matrices of saved inputs,
    rematerialised stages) would otherwise be hoisted into the forward pass and kept alive.
    XLA does not fold ``0 * v`` for floats, so this data dependency survives.
    """
    return x + (0.0 * cotangent.ravel()[0]).astype(x.dtype)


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


def _tap_windows(kernel_size, strides, out):
    """Per tap ``(i, j, l)``: the first and one-past-last padded-input index on each axis."""
    for i in range(kernel_size[0]):
        for j in range(kernel_size[1]):
            for l in range(kernel_size[2]):
                yield (i, j, l), tuple(t + s * (o - 1) + 1 for t, s, o in zip((i, j, l), strides, out))


def _tapsum_matrix(kernel):
    """``(kd, kh, kw, C_in, C_out)`` -> ``(C_in, taps * C_out)``, taps row-major."""
    return jnp.moveaxis(kernel, 3, 0).reshape(kernel.shape[3], -1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_tapsum(x, kernel, strides, pads):
    """All taps in one dot (``C_in -> taps * C_out``), then the shifted tap outputs summed.

    The backward pass scatters the cotangent back into the per-tap layout (``taps * C_out``
    channels, small when ``C_out`` is) and uses two dots again; autodiff of the slices would
    materialise one padded full-size copy per tap instead.
    """
    return _conv_tapsum_fwd(x, kernel, strides, pads)[0]


def _conv_tapsum_fwd(x, kernel, strides, pads):
    kd, kh, kw, c_in, c_out = kernel.shape
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)))
    b, d, h, w, _ = xp.shape
    out = [_out_size(n, k, s) for n, k, s in zip((d, h, w), kernel.shape[:3], strides)]
    z = lax.dot_general(xp, _tapsum_matrix(kernel), (((4,), (0,)), ((), ())))
    z = z.reshape(b, d, h, w, kd * kh * kw, c_out)
    y = None
    for t, (start, limit) in enumerate(_tap_windows(kernel.shape[:3], strides, out)):
        part = lax.slice(z, (0, *start, t, 0), (b, *limit, t + 1, c_out), (1, *strides, 1, 1))
        y = part[..., 0, :] if y is None else y + part[..., 0, :]
    return y, (x, kernel)


def _conv_tapsum_bwd(strides, pads, res, g):
    x, kernel = res
    xp = jnp.pad(tie_to(x, g), ((0, 0), *pads, (0, 0)))
    padded = xp.shape[1:4]
    zero = jnp.zeros((), g.dtype)
    # dz[tap] = g placed at the tap's (strided) window of the padded grid, zeros elsewhere
    dz = jnp.stack([
        lax.pad(g, zero, [(0, 0, 0)] + [(lo, n - hi, s - 1) for lo, hi, n, s in
                                        zip(start, limit, padded, strides)] + [(0, 0, 0)])
        for start, limit in _tap_windows(kernel.shape[:3], strides, g.shape[1:4])
    ], axis=-2).reshape(*xp.shape[:4], -1)
    matrix = _tapsum_matrix(kernel)
    dxp = lax.dot_general(dz, matrix, (((4,), (1,)), ((), ())))
    dx = lax.slice(dxp, (0, *(lo for lo, _ in pads), 0),
                   (x.shape[0], *(lo + n for (lo, _), n in zip(pads, x.shape[1:4])), x.shape[4]))
    dmatrix = lax.dot_general(xp, dz, (((0, 1, 2, 3), (0, 1, 2, 3)), ((), ())))
    dk = jnp.moveaxis(dmatrix.reshape(kernel.shape[3], *kernel.shape[:3], kernel.shape[4]), 0, 3)
    return dx.astype(x.dtype), dk.astype(kernel.dtype)


_conv_tapsum.defvjp(_conv_tapsum_fwd, _conv_tapsum_bwd)


def _patches_w(xp, kw, stride_w, w_out):
    """Taps along the last spatial axis into channels: ``(B, D, H, w_out, kw * C)``, (l, c) order."""
    b, d, h, _, c = xp.shape
    cols = [lax.slice(xp, (0, 0, 0, l, 0), (b, d, h, l + stride_w * (w_out - 1) + 1, c),
                      (1, 1, 1, stride_w, 1)) for l in range(kw)]
    return cols[0] if len(cols) == 1 else jnp.concatenate(cols, axis=-1)


def _tap_rows(patches, i, j, strides, d_out, h_out):
    """The rows of `_patches_w` that kernel offset ``(i, j)`` (traced ints) meets:
    ``(B, d_out, h_out, w_out, kw * C)``."""
    b, _, _, w_out, kc = patches.shape
    sizes = (b, strides[0] * (d_out - 1) + 1, strides[1] * (h_out - 1) + 1, w_out, kc)
    rows = lax.dynamic_slice(patches, (0, i, j, 0, 0), sizes)
    if strides[0] != 1 or strides[1] != 1:
        rows = lax.slice(rows, (0,) * 5, sizes, (1, strides[0], strides[1], 1, 1))
    return rows


def _valid_im2col(xp, kernel, strides):
    """VALID conv as ``kd * kh`` dots of w-patches with ``kernel[i, j]`` (``kw * C_in`` deep), summed.

    Gathering only the ``kw`` taps of one axis keeps the patch matrix ``kw`` (not 27) times the
    input and its concatenation cheap; the products accumulate in f32 inside a loop over the
    ``(i, j)`` offsets, so one product at a time is alive (unrolled, XLA keeps all of them).
    """
    kd, kh, kw, c_in, c_out = kernel.shape
    d_out, h_out, w_out = (_out_size(n, k, s) for n, k, s in zip(xp.shape[1:4], kernel.shape[:3], strides))
    patches = _patches_w(xp, kw, strides[2], w_out)
    kernel = kernel.reshape(kd * kh, kw * c_in, c_out)

    def accumulate(y, tap):
        t, k_t = tap
        rows = _tap_rows(patches, t // kh, t % kh, strides, d_out, h_out)
        return y + lax.dot_general(rows, k_t, (((4,), (0,)), ((), ())),
                                   preferred_element_type=jnp.float32), None

    y0 = jnp.zeros((xp.shape[0], d_out, h_out, w_out, c_out), jnp.float32)
    return lax.scan(accumulate, y0, (jnp.arange(kd * kh), kernel))[0]


def _kernel_grad_dots(xp, g, kernel_shape, strides):
    """d(loss)/d(kernel) of a VALID conv: per ``(i, j)``, the w-patch rows contracted with ``g``."""
    kd, kh, kw, c_in, c_out = kernel_shape
    d_out, h_out, w_out = g.shape[1:4]
    patches = _patches_w(xp, kw, strides[2], w_out)

    def tap_grad(_, t):
        rows = _tap_rows(patches, t // kh, t % kh, strides, d_out, h_out)
        return None, lax.dot_general(rows, g, (((0, 1, 2, 3), (0, 1, 2, 3)), ((), ())),
                                     preferred_element_type=jnp.float32)

    return lax.scan(tap_grad, None, jnp.arange(kd * kh))[1].reshape(kernel_shape)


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
    dk = _kernel_grad_dots(jnp.pad(tie_to(xo, g), ((0, 0), *pads, (0, 0))), g, ko.shape, strides)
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
        lowering = choose_lowering(x.shape[-1], kernel.shape[-1], ksize, strides,
                                   mixed_precision=mixed_precision)
    if lowering == "lax":
        return lax.conv_general_dilated(x, kernel, strides, pads, dimension_numbers=_DIMS_3D)
    if lowering == "conv2d":  # plain autodiff: XLA's 2D conv backward is fast at few channels
        return _valid_conv2d(jnp.pad(x, ((0, 0), *pads, (0, 0))), kernel, strides)
    if lowering == "tapsum":
        return _conv_tapsum(x, kernel, strides, pads)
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


def remat_call(module: nn.Module, train: bool, x: jax.Array, *extra: jax.Array) -> jax.Array:
    """``module(x, train, *extra)``, recomputed in the backward pass instead of storing its
    activations (gradient checkpointing of one backbone stage).

    ``jax.checkpoint`` / ``nn.remat`` save nothing on XLA:CPU: the CPU pipeline drops the
    optimisation barriers, CSE merges the recomputation with the forward pass, and what it
    keeps is scheduled early (measured with ``memory_analysis()``: identical temporaries).
    Here the recomputation runs inside a custom VJP whose input is `tie_to` the incoming
    cotangent, so it can only run once that stage's backward pass starts.

    Args:
      module: a bound submodule taking ``(x, train, *extra)`` and returning one array. Its
        non-param collections (BatchNorm ``batch_stats``) update as usual when ``train``.
      train: static flag passed through.
      x: the activation (float).
      extra: more non-differentiable inputs (integer arrays such as PRNG key data).
    """
    detached = module.clone(parent=None)

    def run(variables, params, x, extra):
        state = {k: v for k, v in variables.items() if k != "params"}
        mutable = ["batch_stats"] if train and "batch_stats" in state else False
        out = detached.apply({"params": params, **state}, x, train, *extra, mutable=mutable)
        return out[0] if mutable else out

    def fn(mdl, x, *extra):
        return mdl(x, train, *extra)

    def fwd(mdl, x, *extra):
        return mdl(x, train, *extra), (mdl.variables, x, extra)

    def bwd(res, ct):
        variables, x, extra = res
        x = tie_to(x, ct)
        _, vjp = jax.vjp(lambda p, x: run(variables, p, x, extra), variables["params"], x)
        d_params, dx = vjp(ct)
        no_grads = tuple(np.zeros(e.shape, jax.dtypes.float0) for e in extra)
        return ({"params": d_params}, dx, *no_grads)

    return nn.custom_vjp(fn, forward_fn=fwd, backward_fn=bwd)(module, x, *extra)
