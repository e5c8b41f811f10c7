"""instant-ngp snapshots (.msgpack, .ingp): import into our field, and export our field.

File: a msgpack map, raw (``.msgpack``) or deflate-compressed (``.ingp``, gzip header; zlib
and raw are accepted too). The parts used here:

* ``encoding``: ``otype`` "HashGrid" (or "Grid" with ``type`` "Hash"), ``n_levels``,
  ``n_features_per_level``, ``log2_hashmap_size``, ``base_resolution``, optional
  ``per_level_scale``; when absent it is ``b = exp(ln(2048 * aabb_scale / N_min) / (L - 1))``.
* ``network`` (density MLP) and ``rgb_network``: ``n_neurons``, ``n_hidden_layers``;
  ``dir_encoding``: spherical harmonics of degree 4 (possibly nested in a Composite).
* ``snapshot``: ``n_params``, ``params_type`` "__half" (or "float"), ``params_binary``
  (the EMA weights), ``density_grid_size`` (128) and ``density_grid_binary`` (fp16 optical
  thickness per cell, 128^3 per cascade, Morton order), ``nerf.aabb_scale``,
  ``nerf.dataset.{scale, offset, aabb_scale}``.

Parameter layout of ``params_binary`` (tiny-cuda-nn), concatenated in this order:

1. density MLP, each layer a row-major ``[out, in]`` matrix, no biases; widths padded to a
   multiple of P: input ``pad(L * F)``, hidden ``n_neurons``, output ``pad(16)``;
2. colour MLP: input ``pad(pad(16) + 16)`` (the density outputs, then 16 SH values),
   hidden layers, output ``pad(3)``;
3. the hash grid: level after level, ``T_l`` entries x F features, features fastest.

P is 16 (current tiny-cuda-nn) or 8 (older CUTLASS builds); the reader computes both
layouts, checks ``n_params`` against them and reports which one matched. Padded input
columns are read as zero-input weights (dropped); padded output rows are dropped.

Frames: a world point p (the transforms.json frame, metres) is ``q = (p_y, p_z, p_x) *
scale + offset`` in instant-ngp's space, and the network sees ``(q - (0.5 - a/2)) / a`` with
``a = aabb_scale``: exactly `nerfrpn_jax.nerf.field.FieldFrame`, so an imported field is a
regular field and is sampled with the same sampler.

Activations are not stored by instant-ngp: density is exp, colour is exp of the output
clamped to [-10, 10] (its defaults). Our exporter also writes
``snapshot.nerf.rgb_activation`` as a string ("exp" or "sigmoid") for our own fields;
the reader honours it when present (strings, or instant-ngp's enum 2 = logistic,
3 = exponential).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
import zlib
from typing import Any, Optional

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid
from nerfrpn_jax.nerf.sh import SH_DEGREE, SH_DIM

PADDINGS = (16, 8)
DENSITY_GRID_SIZE = 128
_GZIP_MAGIC = b"\x1f\x8b"
_ZLIB_FIRST = 0x78
_ACTIVATION_ENUM = {0: "none", 1: "relu", 2: "sigmoid", 3: "exp"}


class SnapshotError(ValueError):
    """A snapshot is unreadable or its layout is not the one expected (message says which)."""


def _pad(n: int, p: int) -> int:
    return hashgrid.next_multiple(n, p)


def mlp_shapes(config: field_lib.FieldConfig, padding: int) -> dict[str, list[tuple[int, int]]]:
    """Padded (out, in) of every layer, as stored, for one padding P."""
    w = config.width
    d_in = _pad(config.grid.output_dim, padding)
    d_out = _pad(field_lib.DENSITY_OUT_DIM, padding)
    density = [(w, d_in)] + [(w, w)] * (config.density_hidden_layers - 1) + [(d_out, w)]
    c_in = _pad(d_out + SH_DIM, padding)
    colour = [(w, c_in)] + [(w, w)] * (config.colour_hidden_layers - 1) + [(_pad(3, padding), w)]
    return {"density": density, "colour": colour}


def n_params_expected(config: field_lib.FieldConfig, padding: int) -> int:
    shapes = mlp_shapes(config, padding)
    mlp = sum(o * i for o, i in shapes["density"] + shapes["colour"])
    return mlp + config.grid.n_params


def params_to_flat(params, config: field_lib.FieldConfig, padding: int = 16) -> np.ndarray:
    """Our params -> the flat float32 ``params_binary`` order (before the fp16 cast)."""
    field_lib.check_params(params, config)
    shapes = mlp_shapes(config, padding)
    chunks = []
    for name in ("density", "colour"):
        for k, (w, (out_p, in_p)) in enumerate(zip(params[name], shapes[name])):
            w = np.asarray(w, np.float32).T  # (out, in)
            stored = np.zeros((out_p, in_p), np.float32)
            if name == "colour" and k == 0:
                # Inputs: density outputs (padded to pad(16)) then the SH values.
                d_out = _pad(field_lib.DENSITY_OUT_DIM, padding)
                stored[: w.shape[0], : field_lib.DENSITY_OUT_DIM] = w[:, : field_lib.DENSITY_OUT_DIM]
                stored[: w.shape[0], d_out : d_out + SH_DIM] = w[:, field_lib.DENSITY_OUT_DIM :]
            else:
                stored[: w.shape[0], : w.shape[1]] = w
            chunks.append(stored.reshape(-1))
    chunks.append(np.asarray(params["hash"], np.float32).reshape(-1))
    return np.concatenate(chunks)


def flat_to_params(flat: np.ndarray, config: field_lib.FieldConfig, padding: int) -> dict:
    """The inverse of `params_to_flat` (padding entries are dropped)."""
    if flat.size != n_params_expected(config, padding):
        raise SnapshotError(
            f"params_binary: {flat.size} values, layout with padding {padding} needs "
            f"{n_params_expected(config, padding)}"
        )
    flat = np.asarray(flat, np.float32)
    shapes = mlp_shapes(config, padding)
    dims = {"density": config.density_layer_dims(), "colour": config.colour_layer_dims()}
    out: dict[str, Any] = {}
    pos = 0
    for name in ("density", "colour"):
        layers = []
        for k, ((out_p, in_p), (d_in, d_out)) in enumerate(zip(shapes[name], dims[name])):
            stored = flat[pos : pos + out_p * in_p].reshape(out_p, in_p)
            pos += out_p * in_p
            if name == "colour" and k == 0:
                dp = _pad(field_lib.DENSITY_OUT_DIM, padding)
                w = np.concatenate(
                    [stored[:d_out, : field_lib.DENSITY_OUT_DIM], stored[:d_out, dp : dp + SH_DIM]], axis=1
                )
            else:
                w = stored[:d_out, :d_in]
            layers.append(np.ascontiguousarray(w.T))  # (in, out)
        out[name] = layers
    out["hash"] = flat[pos:].reshape(config.grid.n_entries, config.grid.n_features).copy()
    return out


# ----------------------------------------------------------------------------- Morton order


def _dilate3(v: np.ndarray) -> np.ndarray:
    v = v.astype(np.uint64) & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


def morton3d(x, y, z) -> np.ndarray:
    """Interleaved bits, x in bit 0, y in bit 1, z in bit 2 (10 bits per axis)."""
    return (_dilate3(np.asarray(x)) | (_dilate3(np.asarray(y)) << 1) | (_dilate3(np.asarray(z)) << 2)).astype(np.int64)


def min_step(cascade: int) -> float:
    """instant-ngp's smallest ray step in cascade ``cascade`` (field units)."""
    return math.sqrt(3.0) / 1024.0 * (2.0**cascade)


def n_cascades(aabb_scale: float) -> int:
    return max(1, int(math.ceil(math.log2(max(aabb_scale, 1.0)))) + 1)


def density_grid_from_field(params, config: field_lib.FieldConfig, size: int = DENSITY_GRID_SIZE) -> np.ndarray:
    """(C, size, size, size) optical thickness ``sigma * min_step(c)`` at cell centres,
    indexed [cascade, qx, qy, qz] in instant-ngp's axes (q = cycled world)."""
    import jax

    geometry = jax.jit(lambda p, x: field_lib.geometry(p, config, x)[0])
    grids = []
    for c in range(n_cascades(config.frame.aabb_scale)):
        half = 2.0 ** (c - 1)
        axis = 0.5 - half + (np.arange(size) + 0.5) / size * 2 * half
        q = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        world = config.frame.field_to_world(q).astype(np.float32)
        sigma = np.concatenate(
            [np.asarray(geometry(params, world[s : s + 65536])) for s in range(0, len(world), 65536)]
        )
        grids.append((sigma * min_step(c)).reshape(size, size, size))
    return np.stack(grids)


def encode_density_grid(grid: np.ndarray) -> bytes:
    """(C, S, S, S) [c, x, y, z] -> fp16 bytes in instant-ngp's Morton order."""
    c, s = grid.shape[0], grid.shape[1]
    idx = np.arange(s)
    x, y, z = np.meshgrid(idx, idx, idx, indexing="ij")
    m = morton3d(x, y, z).reshape(-1)
    out = np.zeros((c, s**3), np.float16)
    out[:, m] = grid.reshape(c, -1).astype(np.float16)
    return out.tobytes()


def decode_density_grid(data: bytes, size: int) -> np.ndarray:
    """fp16 Morton bytes -> (C, S, S, S) float32 [c, x, y, z]."""
    flat = np.frombuffer(data, "<f2").astype(np.float32)
    if flat.size % size**3:
        raise SnapshotError(f"density_grid_binary: {flat.size} values is not a multiple of {size}^3")
    idx = np.arange(size)
    x, y, z = np.meshgrid(idx, idx, idx, indexing="ij")
    m = morton3d(x, y, z).reshape(-1)
    flat = flat.reshape(-1, size**3)
    return flat[:, m].reshape(-1, size, size, size)


# ----------------------------------------------------------------------------- reading


def read_msgpack(path: str) -> dict:
    """Loads a snapshot file: gzip, zlib or raw msgpack."""
    import msgpack

    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise SnapshotError(f"{path}: cannot read ({e.strerror})") from e
    try:
        if data[:2] == _GZIP_MAGIC:
            data = gzip.decompress(data)
        elif len(data) > 1 and data[0] == _ZLIB_FIRST and (data[0] * 256 + data[1]) % 31 == 0:
            data = zlib.decompress(data)
    except (OSError, zlib.error, EOFError) as e:
        raise SnapshotError(f"{path}: corrupt compressed stream ({e})") from e
    try:
        snap = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several unrelated types
        raise SnapshotError(f"{path}: not a msgpack snapshot ({type(e).__name__}: {e})") from e
    if not isinstance(snap, dict):
        raise SnapshotError(f"{path}: expected a msgpack map at the top level")
    return snap


def _get(d: dict, keys: str, path: str, default=None, required=True):
    cur = d
    for k in keys.split("."):
        if not isinstance(cur, dict) or k not in cur:
            if required:
                raise SnapshotError(f"{path}: missing key {keys!r}")
            return default
        cur = cur[k]
    return cur


def _find_sh_degree(enc: Any) -> Optional[int]:
    if isinstance(enc, dict):
        if str(enc.get("otype", "")).lower() == "sphericalharmonics":
            return int(enc.get("degree", 4))
        for v in enc.get("nested", []):
            deg = _find_sh_degree(v)
            if deg is not None:
                return deg
    return None


@dataclasses.dataclass
class ImportedSnapshot:
    """A snapshot as a field.

    Attributes:
      field_config: our field description (frame from the snapshot's scale/offset).
      params: our param pytree (float32 numpy arrays).
      padding: the MLP padding P whose layout matched ``n_params`` (16 or 8).
      density_grid: (C, 128, 128, 128) optical thickness [cascade, qx, qy, qz] or None.
      info: free-form facts (per_level_scale source, n_params, layouts checked).
    """

    field_config: field_lib.FieldConfig
    params: dict
    padding: int
    density_grid: Optional[np.ndarray]
    info: dict


def _activation(snap: dict) -> str:
    value = _get(snap, "snapshot.nerf.rgb_activation", "", None, required=False)
    if value is None:
        value = _get(snap, "nerf.rgb_activation", "", None, required=False)
    if value is None:
        return "exp"
    if isinstance(value, int):
        value = _ACTIVATION_ENUM.get(value, str(value))
    value = {"logistic": "sigmoid", "exponential": "exp"}.get(str(value).lower(), str(value).lower())
    if value not in field_lib.COLOUR_ACTIVATIONS:
        raise SnapshotError(f"unsupported colour activation {value!r}; expected exp or logistic")
    return value


def import_snapshot(path: str) -> ImportedSnapshot:
    """Reads an instant-ngp snapshot into our field representation.

    Raises:
      SnapshotError (a ValueError): unreadable file, missing keys, an encoding or network
        this field cannot represent, or ``n_params`` / ``params_binary`` matching neither
        the padding-16 nor the padding-8 layout (the message lists the expected counts).
    """
    snap = read_msgpack(path)
    enc = _get(snap, "encoding", path)
    otype = str(enc.get("otype", ""))
    if not (otype == "HashGrid" or (otype == "Grid" and str(enc.get("type", "Hash")) == "Hash")):
        raise SnapshotError(f"{path}: encoding.otype {otype!r}; expected 'HashGrid' (or 'Grid' of type 'Hash')")
    if str(enc.get("interpolation", "Linear")) != "Linear":
        raise SnapshotError(f"{path}: encoding.interpolation {enc['interpolation']!r}; expected 'Linear'")
    aabb_scale = float(
        _get(snap, "snapshot.nerf.aabb_scale", path, None, required=False)
        or _get(snap, "snapshot.nerf.dataset.aabb_scale", path, None, required=False)
        or _get(snap, "nerf.aabb_scale", path, 1.0, required=False)
    )
    n_levels = int(enc.get("n_levels", 16))
    base = int(enc.get("base_resolution", 16))
    if "per_level_scale" in enc:
        b, b_source = float(enc["per_level_scale"]), "stored"
    else:
        b = math.exp(math.log(2048.0 * aabb_scale / base) / (n_levels - 1)) if n_levels > 1 else 1.0
        b_source = "recomputed from 2048 * aabb_scale"
    grid = hashgrid.HashGridConfig(
        n_levels=n_levels,
        n_features=int(enc.get("n_features_per_level", 2)),
        log2_table_size=int(enc.get("log2_hashmap_size", 19)),
        base_resolution=base,
        per_level_scale=b,
    )
    net = _get(snap, "network", path)
    rgb_net = _get(snap, "rgb_network", path)
    width = int(net.get("n_neurons", 64))
    if int(rgb_net.get("n_neurons", width)) != width:
        raise SnapshotError(f"{path}: network and rgb_network widths differ; expected equal n_neurons")
    for name, n in (("network", net), ("rgb_network", rgb_net)):
        if str(n.get("activation", "ReLU")) != "ReLU" or str(n.get("output_activation", "None")) != "None":
            raise SnapshotError(f"{path}: {name} activations {n.get('activation')}/{n.get('output_activation')}; expected ReLU/None")
    degree = _find_sh_degree(snap.get("dir_encoding", {"otype": "SphericalHarmonics", "degree": 4}))
    if degree != SH_DEGREE:
        raise SnapshotError(f"{path}: direction encoding SH degree {degree}; expected {SH_DEGREE}")
    scale = float(_get(snap, "snapshot.nerf.dataset.scale", path, 0.33, required=False))
    offset = _get(snap, "snapshot.nerf.dataset.offset", path, [0.5, 0.5, 0.5], required=False)
    config = field_lib.FieldConfig(
        grid=grid,
        frame=field_lib.FieldFrame(scale, tuple(float(v) for v in offset), aabb_scale),
        width=width,
        density_hidden_layers=int(net.get("n_hidden_layers", 1)),
        colour_hidden_layers=int(rgb_net.get("n_hidden_layers", 2)),
        colour_activation=_activation(snap),
    )

    ptype = str(_get(snap, "snapshot.params_type", path, "__half", required=False))
    dtype = {"__half": "<f2", "float": "<f4"}.get(ptype)
    if dtype is None:
        raise SnapshotError(f"{path}: snapshot.params_type {ptype!r}; expected '__half' or 'float'")
    binary = _get(snap, "snapshot.params_binary", path)
    if not isinstance(binary, (bytes, bytearray)) or len(binary) % np.dtype(dtype).itemsize:
        raise SnapshotError(f"{path}: snapshot.params_binary is not a {ptype} binary")
    flat = np.frombuffer(binary, dtype).astype(np.float32)
    n_params = int(_get(snap, "snapshot.n_params", path, flat.size, required=False))
    expected = {p: n_params_expected(config, p) for p in PADDINGS}
    matches = [p for p, n in expected.items() if n == n_params == flat.size]
    if not matches:
        raise SnapshotError(
            f"{path}: n_params {n_params} with {flat.size} values in params_binary; expected "
            + " or ".join(f"{n} (padding {p})" for p, n in expected.items())
            + f" for {n_levels} levels x {grid.n_features} features, 2^{grid.log2_table_size} "
            f"table, width {width}"
        )
    padding = matches[0]
    if not np.isfinite(flat).all():
        raise SnapshotError(f"{path}: params_binary has non-finite values")
    params = flat_to_params(flat, config, padding)

    density_grid = None
    dg = _get(snap, "snapshot.density_grid_binary", path, None, required=False)
    if dg:
        size = int(_get(snap, "snapshot.density_grid_size", path, DENSITY_GRID_SIZE, required=False))
        density_grid = decode_density_grid(bytes(dg), size)
    info = {
        "per_level_scale": b,
        "per_level_scale_source": b_source,
        "n_params": n_params,
        "layouts_checked": {f"padding {p}": n for p, n in expected.items()},
        "layout_matched": f"padding {padding}",
        "aabb_scale": aabb_scale,
        "scale": scale,
        "offset": list(config.frame.offset),
    }
    return ImportedSnapshot(config, params, padding, density_grid, info)


# ----------------------------------------------------------------------------- writing


def export_snapshot(
    path: str,
    params,
    config: field_lib.FieldConfig,
    *,
    padding: int = 16,
    compression: Optional[str] = None,
    density_grid: bool = True,
    write_per_level_scale: bool = True,
) -> dict:
    """Writes our field as an instant-ngp snapshot (atomically).

    Args:
      path: output file; ``compression`` defaults to "gzip" for .ingp, else "none".
      params, config: the field.
      padding: MLP width padding P (16 or 8).
      compression: "gzip", "zlib" or "none".
      density_grid: also write the 128^3 density grid (costs 128^3 field evaluations per
        cascade).
      write_per_level_scale: store ``per_level_scale`` (instant-ngp recomputes it from
        aabb_scale when absent; only omit it when the config uses that value).

    Returns:
      the snapshot dict that was written.
    """
    import msgpack

    if padding not in PADDINGS:
        raise ValueError(f"export_snapshot: padding must be one of {PADDINGS}, found {padding}")
    compression = compression or ("gzip" if path.endswith(".ingp") else "none")
    if compression not in ("gzip", "zlib", "none"):
        raise ValueError(f"export_snapshot: compression must be gzip, zlib or none, found {compression!r}")
    g = config.grid
    if not write_per_level_scale:
        b = math.exp(math.log(2048.0 * config.frame.aabb_scale / g.base_resolution) / (g.n_levels - 1))
        if not math.isclose(b, g.per_level_scale, rel_tol=1e-6):
            raise ValueError(
                f"export_snapshot: per_level_scale {g.per_level_scale} differs from instant-ngp's "
                f"default {b}; it must be written"
            )
    flat = params_to_flat(params, config, padding)
    encoding = {
        "otype": "HashGrid",
        "n_levels": g.n_levels,
        "n_features_per_level": g.n_features,
        "log2_hashmap_size": g.log2_table_size,
        "base_resolution": g.base_resolution,
    }
    if write_per_level_scale:
        encoding["per_level_scale"] = float(g.per_level_scale)

    def mlp(hidden):
        return {"otype": "FullyFusedMLP", "activation": "ReLU", "output_activation": "None",
                "n_neurons": config.width, "n_hidden_layers": hidden}

    snapshot = {
        "n_params": int(flat.size),
        "params_type": "__half",
        "params_binary": flat.astype("<f2").tobytes(),
        "nerf": {
            "aabb_scale": float(config.frame.aabb_scale),
            "rgb_activation": config.colour_activation,
            "dataset": {
                "scale": float(config.frame.scale),
                "offset": [float(v) for v in config.frame.offset],
                "aabb_scale": float(config.frame.aabb_scale),
            },
        },
    }
    if density_grid:
        snapshot["density_grid_size"] = DENSITY_GRID_SIZE
        snapshot["density_grid_binary"] = encode_density_grid(density_grid_from_field(params, config))
    snap = {
        "encoding": encoding,
        "network": mlp(config.density_hidden_layers),
        "rgb_network": mlp(config.colour_hidden_layers),
        "dir_encoding": {"otype": "Composite", "nested": [
            {"n_dims_to_encode": 3, "otype": "SphericalHarmonics", "degree": SH_DEGREE},
            {"otype": "Identity"},
        ]},
        "loss": {"otype": "Huber"},
        "optimizer": {"otype": "Ema", "decay": 0.95, "nested": {"otype": "Adam"}},
        "snapshot": snapshot,
    }
    data = msgpack.packb(snap, use_bin_type=True)
    if compression == "gzip":
        data = gzip.compress(data)
    elif compression == "zlib":
        data = zlib.compress(data)
    files.write_bytes(path, data)
    return snap
