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

Frames (instant-ngp's rules; file named with each). A world point ``p`` is a point of the
transforms.json frame (metres by convention):

1. ``include/neural-graphics-primitives/nerf_loader.h``, ``nerf_position_to_ngp``:
   ``rv = p * scale + offset`` with ``offset`` a vector in WORLD axis order, THEN the axis cycle
   ``q = (rv.y, rv.z, rv.x)``. So ``q = cycle(p) * scale + cycle(offset)``: our
   `FieldFrame` (which adds its offset after the cycle) holds ``cycle(offset)``, and the
   snapshot's ``snapshot.nerf.dataset.offset`` is ``uncycle(FieldFrame.offset)``.
   Camera matrices go the same way (``nerf_matrix_to_ngp``: columns 1 and 2 negated, the
   translation scaled and offset, then the rows cycled). ``from_mitsuba`` frames are refused.
2. ``src/testbed_nerf.cu``, ``load_nerf_post``: the field's box is the cube of side
   ``a = min(2^(NERF_CASCADES - 1), aabb_scale) = aabb_scale`` (a power of two <= 128) centred
   at (0.5, 0.5, 0.5); ``include/neural-graphics-primitives/nerf_device.cuh``,
   ``warp_position``: the network sees ``u = (q - (0.5 - a/2)) / a`` in [0, 1]^3.
3. ``src/nerf_loader.cu``, ``load_nerf``: the dataset frame starts at ``scale = NERF_SCALE =
   0.33``, ``offset = (0.5, 0.5, 0.5)``, ``aabb_scale = 1``; a transforms.json overrides
   them with its ``scale``, ``aabb_scale``, ``offset`` (3 numbers, or one for all axes) and
   then ``aabb`` ([[min], [max]] world), which sets ``scale = 1 / longest side`` and ``offset
   = 0.5 - centre * scale`` and so wins over ``scale`` / ``offset``. `ngp_frame_from_transforms`.
4. ``src/testbed.cu``, ``load_snapshot``: a snapshot loaded alone takes its frame from
   ``snapshot.nerf.dataset`` (scale, offset, aabb_scale) and ``snapshot.nerf.aabb_scale``;
   loaded together with a transforms.json, instant-ngp keeps the json's frame, so the two
   must agree (`import-ngp --transforms` checks it).
5. ``src/testbed.cu``, ``reset_network``: without ``per_level_scale`` it is
   ``exp(ln(2048 * aabb_scale / base_resolution) / (n_levels - 1))``; ``n_features`` (total)
   may replace ``n_levels`` (``n_levels = n_features / n_features_per_level``).

Activations (``src/testbed_nerf.cu``, ``load_nerf_post``; ``nerf_device.cuh``): density is
``exp`` of output 0; colour is ``logistic`` (sigmoid) unless ``snapshot.nerf.dataset.is_hdr``
is true, then ``exp`` of the output clamped to [-10, 10]. Our exporter also writes
``snapshot.nerf.rgb_activation`` ("exp" or "sigmoid"); the reader honours it when present
(strings, or instant-ngp's enum 2 = logistic, 3 = exponential) and writes ``is_hdr`` to match.

Layout of what `export_snapshot` writes: the keys instant-ngp's ``load_snapshot`` reads back
(``src/testbed.cu`` and ``include/neural-graphics-primitives/json_binding.h`` at instant-ngp
commit abe236e, February 2026, snapshot format version 1; tiny-cuda-nn's ``Trainer::serialize``
for ``n_params`` / ``params_type`` / ``params_binary``): ``snapshot.version``, ``mode``
"nerf", ``density_grid_size`` 128 (always), ``density_grid_binary`` (empty when omitted: an
untrained grid), ``training_step``, ``loss``, ``aabb``, ``render_aabb``, ``up_dir``,
``nerf.rgb`` batch counters, and ``nerf.dataset`` with the cameras (``xforms`` in
instant-ngp's space, ``metadata`` focal length / principal point / resolution / lens).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
import zlib
from typing import Any, Optional

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.errors import InputError
from nerfrpn_jax.nerf import field as field_lib
from nerfrpn_jax.nerf import hashgrid
from nerfrpn_jax.nerf.sh import SH_DEGREE, SH_DIM

PADDINGS = (16, 8)
DENSITY_GRID_SIZE = 128
SNAPSHOT_FORMAT_VERSION = 1  # instant-ngp's src/testbed.cu
NERF_SCALE = 0.33  # instant-ngp's default dataset scale (nerf_loader.h)
NERF_OFFSET = (0.5, 0.5, 0.5)  # its default dataset offset, world axis order
MAX_AABB_SCALE = 128  # 2^(NERF_CASCADES - 1), NERF_CASCADES = 8
_GZIP_MAGIC = b"\x1f\x8b"
_ZLIB_FIRST = 0x78
_ACTIVATION_ENUM = {0: "none", 1: "relu", 2: "sigmoid", 3: "exp"}


class SnapshotError(InputError):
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


# ----------------------------------------------------------------------------- frames


def frame_from_ngp(scale: float, offset, aabb_scale: float, where: str = "snapshot") -> field_lib.FieldFrame:
    """Our `FieldFrame` of an instant-ngp dataset frame (rule 1 of the module docstring).

    Args:
      scale: instant-ngp's dataset scale.
      offset: its dataset offset, WORLD axis order: 3 numbers, or one number for all axes.
      aabb_scale: side of the cube in instant-ngp units (a power of two, 1 to 128).
    """
    off = np.asarray(offset, np.float64).reshape(-1)
    if off.size == 1:
        off = np.repeat(off, 3)
    if off.size != 3 or not np.isfinite(off).all():
        raise SnapshotError(f"{where}: offset must be 3 finite numbers (or one), found {offset!r}")
    check_aabb_scale(aabb_scale, where)
    return field_lib.FieldFrame(float(scale), tuple(field_lib.cycle_axes(off)), float(aabb_scale))


def ngp_offset(frame: field_lib.FieldFrame) -> list[float]:
    """instant-ngp's dataset offset (world axis order) of our frame: ``uncycle(frame.offset)``."""
    return [float(v) for v in field_lib.uncycle_axes(np.asarray(frame.offset, np.float64))]


def check_aabb_scale(aabb_scale: float, where: str) -> None:
    """instant-ngp accepts only powers of two up to 128 (``load_nerf_post``)."""
    a = float(aabb_scale)
    if not (1 <= a <= MAX_AABB_SCALE and a == int(a) and (int(a) & (int(a) - 1)) == 0):
        raise SnapshotError(f"{where}: aabb_scale {aabb_scale} is not a power of two in 1..{MAX_AABB_SCALE}")


def ngp_frame_from_transforms(
    meta: dict, path: str = "transforms.json"
) -> tuple[field_lib.FieldFrame, tuple]:
    """The frame instant-ngp gives a capture (rule 3 of the module docstring).

    Returns:
      (frame, keys): the `FieldFrame`, and the names of the json keys that set it (empty when
      instant-ngp's defaults apply: scale 0.33, offset 0.5, aabb_scale 1).

    Raises:
      SnapshotError (a ValueError): a key of the wrong shape, a non-positive scale, an
        aabb_scale that is not a power of two in 1..128, or ``from_mitsuba`` frames.
    """
    if bool(meta.get("from_mitsuba", False)) or "normal_mts_args" in meta:
        raise SnapshotError(f"{path}: from_mitsuba frames (no axis cycle) are not supported")
    scale, offset, aabb_scale = NERF_SCALE, np.asarray(NERF_OFFSET, np.float64), 1.0
    keys = tuple(k for k in ("scale", "aabb_scale", "offset", "aabb") if k in meta)
    try:
        if "scale" in meta:
            scale = float(meta["scale"])
        if "aabb_scale" in meta:
            aabb_scale = float(meta["aabb_scale"])
        if "offset" in meta:
            offset = np.asarray(meta["offset"], np.float64).reshape(-1)
        if "aabb" in meta:
            box = np.asarray(meta["aabb"], np.float64)
            if box.shape != (2, 3):
                raise SnapshotError(f"{path}: 'aabb' must be [[3 mins], [3 maxs]], found shape {box.shape}")
            scale = 1.0 / max(float(np.abs(box[1] - box[0]).max()), 1e-6)
            offset = 0.5 - (box[0] + box[1]) / 2.0 * scale
    except (TypeError, ValueError) as e:
        if isinstance(e, SnapshotError):
            raise
        raise SnapshotError(f"{path}: scale / offset / aabb_scale / aabb must be numbers ({e})") from None
    if not (math.isfinite(scale) and scale > 0):
        raise SnapshotError(f"{path}: scale must be finite and > 0, found {scale}")
    return frame_from_ngp(scale, offset, aabb_scale, path), keys


def ngp_matrix(c2w: np.ndarray, frame: field_lib.FieldFrame) -> np.ndarray:
    """(..., 4, 4) camera-to-world (transforms.json, OpenGL axes) -> (..., 3, 4) instant-ngp
    camera matrix (``nerf_matrix_to_ngp``: columns 1 and 2 negated, translation scaled and
    offset in world order, then rows cycled y, z, x)."""
    m = np.array(c2w, np.float64)[..., :3, :4]
    m[..., :, 1] *= -1.0
    m[..., :, 2] *= -1.0
    m[..., :, 3] = m[..., :, 3] * frame.scale + np.asarray(ngp_offset(frame))
    return m[..., (1, 2, 0), :]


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
    if value is None:  # instant-ngp: logistic unless the dataset is HDR (load_nerf_post)
        hdr = bool(_get(snap, "snapshot.nerf.dataset.is_hdr", "", False, required=False))
        return "exp" if hdr else "sigmoid"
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
        or 1.0
    )
    n_per_level = int(enc.get("n_features_per_level", 2))
    if int(enc.get("n_features", 0)) > 0:  # instant-ngp's alternative to n_levels (testbed.cu)
        if int(enc["n_features"]) % n_per_level:
            raise SnapshotError(f"{path}: encoding.n_features {enc['n_features']} is not a multiple of "
                                f"n_features_per_level {n_per_level}")
        n_levels = int(enc["n_features"]) // n_per_level
    else:
        n_levels = int(enc.get("n_levels", 16))
    base = int(enc.get("base_resolution", 16))
    if "per_level_scale" in enc:
        b, b_source = float(enc["per_level_scale"]), "stored"
    else:
        b = math.exp(math.log(2048.0 * aabb_scale / base) / (n_levels - 1)) if n_levels > 1 else 1.0
        b_source = "recomputed from 2048 * aabb_scale"
    grid = hashgrid.HashGridConfig(
        n_levels=n_levels,
        n_features=n_per_level,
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
    if bool(_get(snap, "snapshot.nerf.dataset.from_mitsuba", path, False, required=False)):
        raise SnapshotError(
            f"{path}: snapshot.nerf.dataset.from_mitsuba frames (no axis cycle) are not supported"
        )
    scale = float(_get(snap, "snapshot.nerf.dataset.scale", path, NERF_SCALE, required=False))
    offset = _get(snap, "snapshot.nerf.dataset.offset", path, list(NERF_OFFSET), required=False)
    config = field_lib.FieldConfig(
        grid=grid,
        frame=frame_from_ngp(scale, offset, aabb_scale, path),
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
        "offset_world_order": ngp_offset(config.frame),
        "colour_activation": config.colour_activation,
    }
    return ImportedSnapshot(config, params, padding, density_grid, info)


# ----------------------------------------------------------------------------- writing


def lens_json(model: str, coeffs, where: str) -> dict:
    """instant-ngp's lens object (json_binding.h) of one of our lenses."""
    k1, k2, k3, k4, p1, p2 = (float(c) for c in coeffs)
    if model == "OPENCV":
        if k3 != 0.0:
            raise ValueError(f"export_snapshot: {where}: instant-ngp's OpenCV lens has no k3 (found {k3})")
        return {"is_fisheye": False, "k1": k1, "k2": k2, "p1": p1, "p2": p2}
    if model == "OPENCV_FISHEYE":
        return {"is_fisheye": True, "k1": k1, "k2": k2, "k3": k3, "k4": k4}
    return {}


def dataset_json(config: field_lib.FieldConfig, cameras=None) -> dict:
    """``snapshot.nerf.dataset`` as instant-ngp's ``from_json(NerfDataset)`` reads it.

    Args:
      cameras: optional `nerfrpn_jax.nerf.rays.Cameras` (the training views): written as
        ``xforms`` (instant-ngp space, `ngp_matrix`), ``paths`` and per-image ``metadata``.
    """
    frame = config.frame
    lo, hi = [0.5 - frame.aabb_scale / 2.0] * 3, [0.5 + frame.aabb_scale / 2.0] * 3
    out = {
        "n_images": 0, "paths": [], "xforms": [], "metadata": [],
        "render_aabb": {"min": lo, "max": hi},
        "render_aabb_to_local": np.eye(3).tolist(),
        "up": [0.0, 1.0, 0.0],  # world +z (our generator's up) after the axis cycle
        "offset": ngp_offset(frame),
        "envmap_resolution": [0, 0],
        "scale": float(frame.scale),
        "aabb_scale": int(frame.aabb_scale),
        "from_mitsuba": False,
        # instant-ngp picks the colour activation from is_hdr (load_nerf_post).
        "is_hdr": config.colour_activation == "exp",
        "wants_importance_sampling": True,
        "n_extra_learnable_dims": 0,
    }
    if cameras is not None and len(cameras):
        m = ngp_matrix(cameras.c2w, frame)
        out["n_images"] = len(cameras)
        out["paths"] = [str(n) for n in cameras.names]
        out["xforms"] = [{"start": x.tolist(), "end": x.tolist()} for x in m]
        out["metadata"] = [
            {"focal_length": [float(cameras.fx[i]), float(cameras.fy[i])],
             "principal_point": [float(cameras.cx[i] / cameras.width), float(cameras.cy[i] / cameras.height)],
             "resolution": [int(cameras.width), int(cameras.height)],
             "rolling_shutter": [0.0, 0.0, 0.0, 0.0],
             "lens": lens_json(cameras.models[i], cameras.distortion[i], f"camera {i}")}
            for i in range(len(cameras))
        ]
    return out


def export_snapshot(
    path: str,
    params,
    config: field_lib.FieldConfig,
    *,
    padding: int = 16,
    compression: Optional[str] = None,
    density_grid: bool = True,
    write_per_level_scale: bool = True,
    cameras=None,
    training_step: int = 0,
    loss: float = 0.0,
) -> dict:
    """Writes our field as an instant-ngp snapshot (atomically), in the layout of the module
    docstring (what instant-ngp's ``load_snapshot`` reads).

    Args:
      path: output file; ``compression`` defaults to "gzip" for .ingp, else "none".
      params, config: the field.
      padding: MLP width padding P (16 or 8; instant-ngp's FullyFusedMLP uses 16).
      compression: "gzip", "zlib" or "none".
      density_grid: also write the 128^3 density grid (costs 128^3 field evaluations per
        cascade); without it an empty grid is written (instant-ngp: never populated).
      write_per_level_scale: store ``per_level_scale`` (instant-ngp recomputes it from
        aabb_scale when absent; only omit it when the config uses that value).
      cameras: optional training cameras for ``snapshot.nerf.dataset``.
      training_step, loss: stored as ``snapshot.training_step`` / ``snapshot.loss``.

    Returns:
      the snapshot dict that was written.
    """
    import msgpack

    if padding not in PADDINGS:
        raise ValueError(f"export_snapshot: padding must be one of {PADDINGS}, found {padding}")
    compression = compression or ("gzip" if path.endswith(".ingp") else "none")
    if compression not in ("gzip", "zlib", "none"):
        raise ValueError(f"export_snapshot: compression must be gzip, zlib or none, found {compression!r}")
    try:
        check_aabb_scale(config.frame.aabb_scale, "export_snapshot")
    except SnapshotError as e:
        raise ValueError(str(e)) from None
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

    a = config.frame.aabb_scale
    cube = {"min": [0.5 - a / 2.0] * 3, "max": [0.5 + a / 2.0] * 3}
    grid_binary = b""
    if density_grid:
        grid_binary = encode_density_grid(density_grid_from_field(params, config))
    snapshot = {
        "version": SNAPSHOT_FORMAT_VERSION,
        "mode": "nerf",
        "n_params": int(flat.size),
        "params_type": "__half",
        "params_binary": flat.astype("<f2").tobytes(),
        "density_grid_size": DENSITY_GRID_SIZE,
        "density_grid_binary": grid_binary,
        "training_step": int(training_step),
        "loss": float(loss),
        "aabb": cube,
        "render_aabb": cube,
        "render_aabb_to_local": np.eye(3).tolist(),
        "up_dir": [0.0, 1.0, 0.0],
        "nerf": {
            "aabb_scale": int(a),
            "rgb_activation": config.colour_activation,
            "rgb": {"rays_per_batch": 4096, "measured_batch_size": 0,
                    "measured_batch_size_before_compaction": 0},
            "dataset": dataset_json(config, cameras),
        },
    }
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
