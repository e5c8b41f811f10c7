"""Swin-S 3D backbone: shifted-window self-attention on voxel grids.

Layer structure (``width_mult = depth_mult = 1``):

* patch embedding: conv 4^3 stride 4 ``C_in -> 96`` (with bias), LayerNorm;
* stage ``k`` = 1..4 with width ``96 * 2^(k-1)`` (96/192/384/768), depth 2/2/18/2 and 3/6/12/24
  heads; stages 2-4 start with 2x2x2 patch merging (concatenate the 8 neighbours, LayerNorm(8C),
  linear ``8C -> 2C`` without bias); outputs at strides 4/8/16/32 with no extra norm;
* block: ``x + DropPath(W-MSA(LN(x)))`` then ``x + DropPath(MLP(LN(x)))``, MLP ``C -> 4C`` GELU
  (exact) ``-> C``; attention in 4^3 windows, shifted by 2 on odd blocks with the usual
  region mask; qkv (with bias) and output projection; a 3D relative position bias table of
  ``(2*4 - 1)^3 = 343`` rows per head;
* stochastic depth: rates rising linearly from 0 to 0.1 over all blocks, applied per sample
  when ``train`` (needs a ``'dropout'`` rng), identity otherwise.

``remat`` recomputes each stage in the backward pass (`remat_call`).

For 4 input channels this has 50,458,422 parameters. All LayerNorms use epsilon 1e-5.

Windows and grids that do not divide: a window never exceeds the grid (an axis of ``n <= 4``
tokens gets an ``n``-long window and no shift, as in Video Swin); otherwise the tokens are
zero-padded to a multiple of the window after the first LayerNorm and the padded tokens are
masked out as attention keys (our choice: padding never changes real tokens), then cropped.
"""

from __future__ import annotations

import itertools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.models.conv3d import Conv3D, remat_call
from nerfrpn_jax.models.padding import validate_grid

EMBED_DIM = 96
DEPTHS = (2, 2, 18, 2)
NUM_HEADS = (3, 6, 12, 24)

_MASKED = -1e9  # added to masked attention logits
_DENSE_INIT = nn.initializers.truncated_normal(0.02)


def _scaled(n: int, mult: float) -> int:
    return max(1, int(round(n * mult)))


def _layer_norm(dtype, name):
    return nn.LayerNorm(epsilon=1e-5, dtype=dtype, name=name)


def window_partition(x: jax.Array, window: Sequence[int]) -> jax.Array:
    """``(B, D, H, W, C)`` (divisible by ``window``) -> ``(B * nW, prod(window), C)``, windows row-major."""
    b, d, h, w, c = x.shape
    wd, wh, ww = window
    x = x.reshape(b, d // wd, wd, h // wh, wh, w // ww, ww, c)
    return x.transpose(0, 1, 3, 5, 2, 4, 6, 7).reshape(-1, wd * wh * ww, c)


def window_reverse(windows: jax.Array, window: Sequence[int], shape: Sequence[int]) -> jax.Array:
    """Inverse of `window_partition` for a grid of ``shape = (B, D, H, W)``."""
    b, d, h, w = shape
    wd, wh, ww = window
    x = windows.reshape(b, d // wd, h // wh, w // ww, wd, wh, ww, -1)
    return x.transpose(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, d, h, w, -1)


def relative_position_index(window: Sequence[int], table_window: int) -> np.ndarray:
    """``(N, N)`` rows into the ``(2 * table_window - 1)^3`` bias table for a window of ``N`` tokens."""
    coords = np.stack(np.meshgrid(*[np.arange(n) for n in window], indexing="ij")).reshape(3, -1)
    rel = coords[:, :, None] - coords[:, None, :] + (table_window - 1)  # (3, N, N), >= 0
    side = 2 * table_window - 1
    return (rel[0] * side + rel[1]) * side + rel[2]


def window_groups(padded: Sequence[int], valid: Sequence[int], window: Sequence[int],
                  shift: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Per window token, the shift region id and whether it is a real (unpadded) token.

    The grid of ``padded`` tokens has been rolled by ``-shift``; tokens may attend to each
    other only inside one region (the cyclic shift glues far-apart regions into one window).

    Returns:
      ``(region (nW, N) int32, real (nW, N) bool)``, windows in `window_partition` order.
    """
    region = np.zeros(padded, np.int32)
    axis_slices = [
        (slice(0, -w), slice(-w, -s), slice(-s, None)) if s else (slice(None),)
        for w, s in zip(window, shift)
    ]
    for rid, (sd, sh, sw) in enumerate(itertools.product(*axis_slices)):
        region[sd, sh, sw] = rid
    real = np.zeros(padded, bool)
    real[: valid[0], : valid[1], : valid[2]] = True
    real = np.roll(real, [-s for s in shift], axis=(0, 1, 2))
    part = lambda a: np.asarray(window_partition(a[None, ..., None], window))[..., 0]
    return part(region), part(real)


def drop_path(x: jax.Array, rate: float, train: bool, key: jax.Array | None) -> jax.Array:
    """Stochastic depth: zero a sample's residual branch with probability ``rate`` and scale
    the kept ones by ``1 / (1 - rate)`` when ``train``; identity otherwise."""
    if not train or rate == 0.0:
        return x
    if key is None:
        raise ValueError("SwinS: training with stochastic depth needs a 'dropout' rng")
    keep = 1.0 - rate
    mask = jax.random.bernoulli(key, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return jnp.where(mask, x / keep, 0.0).astype(x.dtype)


class WindowAttention3D(nn.Module):
    """Multi-head self-attention inside windows with a learned 3D relative position bias."""

    dim: int
    num_heads: int
    table_window: int
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, window: Sequence[int], mask: jax.Array | None) -> jax.Array:
        """``x (B * nW, N, C)``, ``mask (nW, N, N)`` additive or None -> ``(B * nW, N, C)``."""
        bw, n, c = x.shape
        head_dim = c // self.num_heads
        qkv = nn.Dense(3 * c, dtype=self.dtype, kernel_init=_DENSE_INIT, name="qkv")(x)
        q, k, v = qkv.reshape(bw, n, 3, self.num_heads, head_dim).transpose(2, 0, 3, 1, 4)
        logits = jnp.einsum("bhqd,bhkd->bhqk", q * head_dim ** -0.5, k).astype(jnp.float32)
        table = self.param("relative_position_bias_table", _DENSE_INIT,
                           ((2 * self.table_window - 1) ** 3, self.num_heads), jnp.float32)
        index = relative_position_index(window, self.table_window)
        logits = logits + table[index.reshape(-1)].reshape(n, n, -1).transpose(2, 0, 1)
        if mask is not None:
            nw = mask.shape[0]
            logits = (logits.reshape(bw // nw, nw, self.num_heads, n, n) + mask[None, :, None]
                      ).reshape(bw, self.num_heads, n, n)
        attn = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bhkd->bqhd", attn, v).reshape(bw, n, c)
        return nn.Dense(c, dtype=self.dtype, kernel_init=_DENSE_INIT, name="proj")(out)


class SwinBlock3D(nn.Module):
    """One (shifted-)window transformer block on ``(B, D, H, W, C)``."""

    num_heads: int
    window: int = 4
    shifted: bool = False
    mlp_ratio: float = 4.0
    drop_path: float = 0.0
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, key: jax.Array | None = None) -> jax.Array:
        """``key``: PRNG key for stochastic depth (needed when training with ``drop_path > 0``)."""
        keys = (None, None) if key is None else tuple(jax.random.split(key))
        b, d, h, w, c = x.shape
        dims = (d, h, w)
        window = tuple(min(self.window, n) for n in dims)
        shift = tuple(self.window // 2 if (self.shifted and n > self.window) else 0 for n in dims)
        padded = tuple(-(-n // wn) * wn for n, wn in zip(dims, window))

        y = _layer_norm(self.dtype, "norm1")(x)
        y = jnp.pad(y, [(0, 0)] + [(0, p - n) for p, n in zip(padded, dims)] + [(0, 0)])
        if any(shift):
            y = jnp.roll(y, [-s for s in shift], axis=(1, 2, 3))
        mask = None
        if any(shift) or padded != dims:
            region, real = window_groups(padded, dims, window, shift)
            allowed = (region[:, :, None] == region[:, None, :]) & real[:, None, :]
            mask = jnp.where(jnp.asarray(allowed), 0.0, _MASKED).astype(jnp.float32)
        y = WindowAttention3D(c, self.num_heads, self.window, dtype=self.dtype, name="attn")(
            window_partition(y, window), window, mask)
        y = window_reverse(y, window, (b,) + padded)
        if any(shift):
            y = jnp.roll(y, shift, axis=(1, 2, 3))
        x = x + drop_path(y[:, :d, :h, :w], self.drop_path, train, keys[0])

        y = _layer_norm(self.dtype, "norm2")(x)
        y = nn.Dense(int(c * self.mlp_ratio), dtype=self.dtype, kernel_init=_DENSE_INIT, name="fc1")(y)
        y = nn.Dense(c, dtype=self.dtype, kernel_init=_DENSE_INIT, name="fc2")(nn.gelu(y, approximate=False))
        return x + drop_path(y, self.drop_path, train, keys[1])


class PatchMerging3D(nn.Module):
    """2x2x2 neighbours -> channels (8C), LayerNorm(8C), linear ``8C -> out_dim`` (no bias)."""

    out_dim: int
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = jnp.pad(x, [(0, 0)] + [(0, n % 2) for n in x.shape[1:4]] + [(0, 0)])
        parts = [x[:, i::2, j::2, k::2] for i, j, k in itertools.product(range(2), repeat=3)]
        x = _layer_norm(self.dtype, "norm")(jnp.concatenate(parts, axis=-1))
        return nn.Dense(self.out_dim, use_bias=False, dtype=self.dtype, kernel_init=_DENSE_INIT,
                        name="reduction")(x)


class SwinStage(nn.Module):
    """Optional patch merging (to ``dim``), then ``len(drop_paths)`` blocks alternating shift."""

    dim: int
    num_heads: int
    drop_paths: Sequence[float]
    merge: bool
    window: int = 4
    mlp_ratio: float = 4.0
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, key_data: jax.Array | None = None) -> jax.Array:
        """``key_data``: raw PRNG key data (uint32) for stochastic depth, or None."""
        if self.merge:
            x = PatchMerging3D(self.dim, dtype=self.dtype, name="merge")(x)
        key = None if key_data is None else jax.random.wrap_key_data(key_data)
        for i, rate in enumerate(self.drop_paths):
            x = SwinBlock3D(self.num_heads, self.window, shifted=i % 2 == 1, mlp_ratio=self.mlp_ratio,
                            drop_path=rate, dtype=self.dtype, name=f"block{i + 1}")(
                x, train, None if key is None else jax.random.fold_in(key, i))
        return x


class SwinS(nn.Module):
    """Swin-S 3D backbone: ``(B, W, L, H, C_in)`` -> 4 maps at strides 4/8/16/32.

    Attributes:
      width_mult: scales the embedding width (96); each stage's width must stay divisible
        by its head count (3/6/12/24), e.g. 0.25 -> 24/48/96/192.
      depth_mult: scales the blocks per stage (2/2/18/2).
      window, drop_path_rate, mlp_ratio: 4, 0.1, 4 in the paper.
      lowering, mixed_precision: passed to the patch-embedding `Conv3D`.
      remat: rematerialise each stage in the backward pass.
      dtype: computation dtype (None: inferred).
    """

    width_mult: float = 1.0
    depth_mult: float = 1.0
    window: int = 4
    drop_path_rate: float = 0.1
    mlp_ratio: float = 4.0
    lowering: str = "auto"
    mixed_precision: bool = False
    remat: bool = False
    dtype: Any = None

    patch_size = 4

    @property
    def feature_strides(self) -> tuple[int, int, int, int]:
        return tuple(self.patch_size * 2 ** i for i in range(4))

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        validate_grid(x, self.feature_strides[-1], "SwinS")
        dims = [_scaled(EMBED_DIM, self.width_mult) * 2 ** i for i in range(4)]
        for dim, heads in zip(dims, NUM_HEADS):
            if dim % heads:
                raise ValueError(f"SwinS: width_mult={self.width_mult} gives stage width {dim}, "
                                 f"not divisible by its {heads} heads")
        depths = [_scaled(n, self.depth_mult) for n in DEPTHS]
        rates = np.linspace(0.0, self.drop_path_rate, sum(depths)).tolist()
        x = Conv3D(dims[0], self.patch_size, self.patch_size, "VALID", lowering=self.lowering,
                   mixed_precision=self.mixed_precision, dtype=self.dtype, name="patch_embed")(x)
        x = _layer_norm(self.dtype, "patch_norm")(x)
        # explicit keys, so a rematerialised stage redraws the same stochastic-depth masks
        key = self.make_rng("dropout") if train and self.drop_path_rate > 0 else None
        features, start = [], 0
        for i, (dim, heads, depth) in enumerate(zip(dims, NUM_HEADS, depths)):
            stage = SwinStage(dim, heads, tuple(rates[start:start + depth]), merge=i > 0,
                              window=self.window, mlp_ratio=self.mlp_ratio, dtype=self.dtype,
                              name=f"stage{i + 1}")
            extra = () if key is None else (jax.random.key_data(jax.random.fold_in(key, i)),)
            x = remat_call(stage, train, x, *extra) if self.remat else stage(x, train, *extra)
            features.append(x)
            start += depth
        return features
