"""The radiance field: hash grid -> density MLP -> colour MLP, as pure functions of a pytree.

Architecture (instant-ngp's "NerfNetwork"; every MLP has ReLU hidden layers and no biases,
like tiny-cuda-nn's fully fused MLPs):

    u = frame.world_to_unit(p)                                  (..., 3) in [0, 1]^3
    h = hashgrid.encode(params["hash"], u)                      (..., L * F)
    g = MLP_density(h)                                          (..., 16)
    sigma = trunc_exp(g[..., 0])                                density per field unit length
    c = act(MLP_colour(concat(g, sh_basis(frame.dir(d)))))      (..., 3), d = view direction

``g`` (all 16 outputs, the first being log density, the other 15 geometry features) feeds
the colour MLP with the 16 degree-4 SH values of the direction: 32 inputs, like
instant-ngp. Points outside the unit cube have zero density.

Frames and units. The field lives in instant-ngp's coordinates: a world point ``p``
(metres, the transforms.json frame) maps to ``q = cycle(p) * scale + offset`` with
``cycle(x, y, z) = (y, z, x)``, and the network sees ``u = (q - (0.5 - a/2)) / a`` over the
cube of side ``a = aabb_scale`` centred at 0.5. Densities are per unit length of ``q``
(instant-ngp's convention, the one of the released 3D-FRONT grids): a world step of
``dt`` metres has optical depth ``sigma * dt * scale``. Directions map by ``cycle`` only.

Parameters are a plain dict (the snapshot import/export maps onto it one to one):

    {"hash": (n_entries, F),
     "density": [W0 (L*F, width), ..., W_last (width, 16)],
     "colour":  [W0 (32, width), ..., W_last (width, 3)]}

Matrices are stored (in, out) so a layer is ``x @ W``; instant-ngp stores (out, in).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nerfrpn_jax.nerf import hashgrid
from nerfrpn_jax.nerf.edit import inside_boxes
from nerfrpn_jax.nerf.sh import SH_DIM, sh_basis

DENSITY_OUT_DIM = 16  # log density + 15 geometry features (instant-ngp's fixed width)
COLOUR_ACTIVATIONS = ("exp", "sigmoid")
# exp() argument bound of the truncated-exp density gradient and of the exp colour.
_TRUNC_EXP_MAX = 15.0
_COLOUR_EXP_CLAMP = 10.0
# Largest log density the field returns: exp(30) ~ 1e13 per field unit is opaque over any
# step (alpha = 1 to float precision) and keeps optical depths and their sums finite in f32.
# Without the bound a log density past ~88 overflows to inf and compositing turns it into NaN
# (seen in training: once a sample is opaque its gradient vanishes and Adam's normalised
# steps let the log density drift upwards without limit).
LOG_DENSITY_MAX = 30.0

Params = dict[str, Any]


@jax.custom_jvp
def trunc_exp(x):
    """exp(min(x, LOG_DENSITY_MAX)) whose derivative is exp(min(x, 15)) (bounded early
    gradients, as instant-ngp; the derivative stays positive above the bound so a loss that
    wants less density still pulls it down)."""
    return jnp.exp(jnp.minimum(x, LOG_DENSITY_MAX))


@trunc_exp.defjvp
def _trunc_exp_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return trunc_exp(x), jnp.exp(jnp.minimum(x, _TRUNC_EXP_MAX)) * dx


@dataclasses.dataclass(frozen=True)
class FieldFrame:
    """World (metres) <-> field coordinates, instant-ngp's convention.

    Attributes:
      scale: world metres -> field units (instant-ngp's nerf.dataset.scale).
      offset: (3,) added after scaling, in field units, in the cycled (y, z, x) order.
      aabb_scale: side of the field's cube (centred at 0.5) in field units.
    """

    scale: float
    offset: tuple[float, float, float]
    aabb_scale: float = 1.0

    def __post_init__(self):
        offset = tuple(float(v) for v in np.asarray(self.offset, np.float64).reshape(-1))
        if len(offset) != 3 or not all(map(math.isfinite, offset)):
            raise ValueError(f"FieldFrame: offset must be 3 finite numbers, found {self.offset}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"FieldFrame: scale must be finite and > 0, found {self.scale}")
        if not (math.isfinite(self.aabb_scale) and self.aabb_scale > 0):
            raise ValueError(f"FieldFrame: aabb_scale must be > 0, found {self.aabb_scale}")
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "aabb_scale", float(self.aabb_scale))

    @classmethod
    def enclosing(cls, bbox_min, bbox_max, margin: float = 0.0) -> "FieldFrame":
        """The frame whose unit cube (aabb_scale 1) is the smallest cube around a world box.

        Args:
          bbox_min, bbox_max: (3,) world box corners, metres.
          margin: extra fraction of the longest side added around the box.
        """
        lo = np.asarray(bbox_min, np.float64)
        hi = np.asarray(bbox_max, np.float64)
        side = float((hi - lo).max()) * (1.0 + 2.0 * margin)
        if not side > 0:
            raise ValueError(f"FieldFrame.enclosing: empty box {lo} .. {hi}")
        centre = cycle_axes((lo + hi) / 2.0)
        scale = 1.0 / side
        return cls(scale, tuple(0.5 - centre * scale), 1.0)

    def world_to_field(self, points):
        """(..., 3) world metres -> (..., 3) field units q (cycled axes)."""
        return cycle_axes(points) * self.scale + jnp.asarray(self.offset, jnp.float32)

    def field_to_world(self, q):
        """(..., 3) field units -> world metres (numpy or jnp in, same kind out)."""
        xp = jnp if isinstance(q, jax.Array) else np
        return uncycle_axes((q - xp.asarray(self.offset)) / self.scale)

    def world_to_unit(self, points):
        """(..., 3) world metres -> (..., 3) network input u (the unit cube is the field)."""
        q = self.world_to_field(points)
        return (q - (0.5 - self.aabb_scale / 2.0)) / self.aabb_scale

    def direction(self, directions):
        """(..., 3) world directions -> field directions (axis cycle only)."""
        return cycle_axes(directions)

    def world_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World (metres) corners of the field's cube, float64 (3,) each."""
        lo = np.full(3, 0.5 - self.aabb_scale / 2.0)
        hi = np.full(3, 0.5 + self.aabb_scale / 2.0)
        return self.field_to_world(lo), self.field_to_world(hi)


def cycle_axes(v):
    """(x, y, z) -> (y, z, x) on the last axis (instant-ngp's axis order)."""
    return v[..., (1, 2, 0)]


def uncycle_axes(v):
    """(y, z, x) -> (x, y, z); the inverse of `cycle_axes`."""
    return v[..., (2, 0, 1)]


@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """Static architecture of a field (hashable: a jit static argument).

    Attributes:
      grid: the hash encoding.
      width: hidden width of both MLPs.
      density_hidden_layers: hidden layers of the density MLP (instant-ngp: 1).
      colour_hidden_layers: hidden layers of the colour MLP (instant-ngp: 2).
      colour_activation: "exp" (instant-ngp's default, exp of the output clamped to
        [-10, 10]) or "sigmoid".
      frame: world <-> field map.
      removed_boxes: world boxes (x, y, z, w, l, h, theta), metres, inside which the
        density is zero (scene editing, `nerfrpn_jax.nerf.edit`); () for none.
    """

    grid: hashgrid.HashGridConfig
    frame: FieldFrame
    width: int = 64
    density_hidden_layers: int = 1
    colour_hidden_layers: int = 2
    colour_activation: str = "sigmoid"
    removed_boxes: tuple = ()

    def __post_init__(self):
        boxes = np.asarray(self.removed_boxes, np.float64).reshape(-1, 7) if len(self.removed_boxes) else ()
        object.__setattr__(self, "removed_boxes", tuple(tuple(float(v) for v in b) for b in boxes))
        if self.colour_activation not in COLOUR_ACTIVATIONS:
            raise ValueError(
                f"FieldConfig: colour_activation must be one of {COLOUR_ACTIVATIONS}, "
                f"found {self.colour_activation!r}"
            )
        if self.width < 1 or self.density_hidden_layers < 1 or self.colour_hidden_layers < 1:
            raise ValueError("FieldConfig: width and hidden layer counts must be >= 1")

    def density_layer_dims(self) -> list[tuple[int, int]]:
        """(in, out) of each density MLP layer."""
        dims = [self.grid.output_dim] + [self.width] * self.density_hidden_layers
        return list(zip(dims, dims[1:] + [DENSITY_OUT_DIM]))

    def colour_layer_dims(self) -> list[tuple[int, int]]:
        """(in, out) of each colour MLP layer."""
        dims = [DENSITY_OUT_DIM + SH_DIM] + [self.width] * self.colour_hidden_layers
        return list(zip(dims, dims[1:] + [3]))

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["frame"]["offset"] = list(self.frame.offset)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "FieldConfig":
        d = dict(d)
        grid = hashgrid.HashGridConfig(**d.pop("grid"))
        frame = FieldFrame(**d.pop("frame"))
        return cls(grid=grid, frame=frame, **d)


def _init_dense(key, fan_in: int, fan_out: int) -> jax.Array:
    # He-uniform for ReLU networks.
    limit = math.sqrt(6.0 / fan_in)
    return jax.random.uniform(key, (fan_in, fan_out), jnp.float32, -limit, limit)


def init_field(key: jax.Array, config: FieldConfig) -> Params:
    """Random parameters for ``config`` (see the module docstring for the layout)."""
    k_hash, k_density, k_colour = jax.random.split(key, 3)
    density_dims = config.density_layer_dims()
    colour_dims = config.colour_layer_dims()
    return {
        "hash": hashgrid.init_table(k_hash, config.grid),
        "density": [
            _init_dense(k, i, o)
            for k, (i, o) in zip(jax.random.split(k_density, len(density_dims)), density_dims)
        ],
        "colour": [
            _init_dense(k, i, o)
            for k, (i, o) in zip(jax.random.split(k_colour, len(colour_dims)), colour_dims)
        ],
    }


def check_params(params: Params, config: FieldConfig) -> None:
    """Raises a ValueError naming the first array whose shape does not match ``config``."""
    expected = {
        "hash": [(config.grid.n_entries, config.grid.n_features)],
        "density": config.density_layer_dims(),
        "colour": config.colour_layer_dims(),
    }
    for name, shapes in expected.items():
        arrays = params[name] if name != "hash" else [params["hash"]]
        if len(arrays) != len(shapes):
            raise ValueError(f"field params[{name!r}]: expected {len(shapes)} arrays, found {len(arrays)}")
        for i, (a, shape) in enumerate(zip(arrays, shapes)):
            if tuple(a.shape) != tuple(shape):
                raise ValueError(
                    f"field params[{name!r}][{i}]: expected shape {tuple(shape)}, found {a.shape}"
                )


def _mlp(layers, x):
    for w in layers[:-1]:
        x = jax.nn.relu(x @ w)
    return x @ layers[-1]


def geometry(params: Params, config: FieldConfig, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Density and geometry features at world points.

    Args:
      points: (..., 3) world coordinates, metres.

    Returns:
      sigma (...,) density per field unit length (0 outside the field's cube and inside
      ``config.removed_boxes``), and
      g (..., 16) the density MLP output (g[..., 0] is log density).
    """
    u = config.frame.world_to_unit(points)
    inside = jnp.all((u >= 0.0) & (u <= 1.0), axis=-1)
    h = hashgrid.encode(params["hash"], config.grid, jnp.clip(u, 0.0, 1.0))
    g = _mlp(params["density"], h)
    if config.removed_boxes:
        inside &= ~inside_boxes(points, config.removed_boxes)
    sigma = jnp.where(inside, trunc_exp(g[..., 0]), 0.0)
    return sigma, g


def colour_activation(raw: jax.Array, config: FieldConfig) -> jax.Array:
    if config.colour_activation == "exp":
        return jnp.exp(jnp.clip(raw, -_COLOUR_EXP_CLAMP, _COLOUR_EXP_CLAMP))
    return jax.nn.sigmoid(raw)


def colour(params: Params, config: FieldConfig, g: jax.Array, directions: jax.Array) -> jax.Array:
    """(..., 3) RGB from geometry features g (..., 16) and unit world directions (..., 3)."""
    sh = sh_basis(config.frame.direction(directions))
    return colour_activation(_mlp(params["colour"], jnp.concatenate([g, sh], axis=-1)), config)


def colour_multi_view(
    params: Params, config: FieldConfig, g: jax.Array, directions: jax.Array
) -> jax.Array:
    """Mean RGB over several directions without re-running the grid.

    The first colour layer splits into a geometry part and a direction part,
    ``[g, sh] @ W0 = g @ W0[:16] + sh @ W0[16:]``, so the direction part is computed once
    per direction.

    Args:
      g: (N, 16) geometry features.
      directions: (D, 3) unit world directions.

    Returns:
      (N, 3) RGB averaged over the D directions.
    """
    w0 = params["colour"][0]
    sh = sh_basis(config.frame.direction(directions))  # (D, 16)
    hidden = g @ w0[:DENSITY_OUT_DIM]  # (N, width)
    hidden = hidden[:, None, :] + (sh @ w0[DENSITY_OUT_DIM:])[None, :, :]  # (N, D, width)
    rgb = colour_activation(_mlp(params["colour"][1:], jax.nn.relu(hidden)), config)
    return rgb.mean(axis=1)


def evaluate(
    params: Params, config: FieldConfig, points: jax.Array, directions: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """sigma (...,) per field unit and rgb (..., 3) at world points seen along directions."""
    sigma, g = geometry(params, config, points)
    return sigma, colour(params, config, g, directions)


def density_lengths(config: FieldConfig, world_lengths):
    """World lengths (metres) -> field units, the length unit of sigma."""
    return world_lengths * config.frame.scale
