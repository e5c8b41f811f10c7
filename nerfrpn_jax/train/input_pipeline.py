"""Host-side input: scenes of a split -> fixed-shape, device-sharded batches in a seeded order.

Data order. Training iterates over epochs; epoch e visits the train scenes in the order
``epoch_permutation(seed, e, n)`` (a NumPy permutation seeded by ``(seed, e)``), in
``n // global_batch`` batches (the remainder of an epoch is dropped). Step k therefore always
reads the same scenes, whatever happened before: resuming at step k reproduces the batches
of an uninterrupted run, and the order does not depend on the number of devices or
processes (`global_batch_indices`).

Sharding. The global batch of B scenes is split over P processes x D local devices:
process p loads scenes ``[p B / P, (p + 1) B / P)`` of it, and those are reshaped to
``(D, B / (P D), ...)`` for `jax.pmap`. Each scene carries ``index``, its position in the
global batch, which the train step uses to derive the scene's augmentation key, so a scene is
augmented the same way on 1 or on 8 devices.

Shapes. Every train batch is padded (`nerfrpn_jax.data.batching.pad_batch`) to one shape
fixed for the run (`SplitInfo.pad_shape`, from all the split's grid shapes: their maximum
rounded up to ``pad_multiple``, square in (W, L) when rot90 augmentation is on) and one box
capacity, so the train step compiles once.

Batches are dicts of numpy arrays (leading axes (D, b)): ``grid`` (.., W, L, H, 4) R, G, B,
alpha; ``mask`` (.., W, L, H) bool; ``boxes`` (.., G, 7) voxels; ``box_mask`` (.., G);
``sizes`` (.., 3) int32 unpadded (W, L, H); ``index`` (..,) int32; ``valid`` (..,) bool (False
for the filler scenes that complete the last eval batch). The scene names travel beside the
arrays (`HostBatch.names`), never into the jitted step.

Categories. A `SceneSource` given a category vocabulary (a two-stage config's
``rcnn.categories``) also loads each scene's ``labels/<scene>.json`` and batches carry
``labels`` (.., G) int32: the box's category id (1..K, its name's position in the vocabulary
+ 1), -1 for padding rows and for every box of a scene without a labels file. A name outside
the vocabulary is a `DatasetError` naming the file.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from nerfrpn_jax.data.batching import padded_shape, pad_batch
from nerfrpn_jax.data.layout import (
    DatasetError,
    MissingFileError,
    features_path,
    labels_path,
    load_scene,
    load_split,
    obb_path,
    resolve_split_file,
)


@dataclasses.dataclass(frozen=True)
class HostBatch:
    """One process's share of a batch: ``arrays`` (module docstring) and the scene names
    (``names[d][i]`` for device d, slot i; "" for filler scenes)."""

    arrays: dict[str, np.ndarray]
    names: tuple[tuple[str, ...], ...]

    def flat_names(self) -> list[str]:
        return [n for device in self.names for n in device if n]


def _npz_member_shape(path: Path, key: str) -> tuple[int, ...] | None:
    """Shape of array ``key`` in an .npz, read from its header only (no decompression of the data)."""
    with zipfile.ZipFile(path) as z:
        name = f"{key}.npy"
        if name not in z.namelist():
            return None
        with z.open(name) as f:
            major, _ = np.lib.format.read_magic(f)
            fmt = np.lib.format
            shape, _, _ = (fmt.read_array_header_1_0 if major == 1 else fmt.read_array_header_2_0)(f)
    return tuple(int(s) for s in shape)


def scene_grid_shape(root, name: str) -> tuple[int, int, int]:
    """(W, L, H) of a scene's grid from its features file (headers and ``resolution`` only)."""
    path = features_path(root, name)
    if not path.is_file():
        raise MissingFileError(f"{path}: features file not found (scene {name!r})")
    try:
        shape = _npz_member_shape(path, "rgbsigma")
        if shape is not None and len(shape) == 4:
            return shape[:3]
        with np.load(path, allow_pickle=False) as data:
            if "resolution" not in data.files:
                raise DatasetError(f"{path}: flat rgbsigma without a resolution key")
            res = np.asarray(data["resolution"]).reshape(-1)
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read features file ({e})") from e
    if res.shape != (3,):
        raise DatasetError(f"{path}: resolution must hold 3 values, found {res}")
    return tuple(int(v) for v in res)


def scene_box_count(root, name: str) -> int:
    path = obb_path(root, name)
    if not path.is_file():
        raise MissingFileError(f"{path}: obb file not found (scene {name!r})")
    boxes = np.load(path, mmap_mode="r", allow_pickle=False)
    return int(boxes.shape[0]) if boxes.size else 0


@dataclasses.dataclass(frozen=True)
class SplitInfo:
    """The scenes of one split and the fixed batch geometry derived from all of them.

    Attributes:
      root: dataset directory. names: scene names in split-file order.
      shapes: (W, L, H) per scene. box_counts: boxes per scene.
      pad_shape: the (W, L, H) every batch is padded to. max_boxes: box capacity G.
    """

    root: Path
    names: tuple[str, ...]
    shapes: tuple[tuple[int, int, int], ...]
    box_counts: tuple[int, ...]
    pad_shape: tuple[int, int, int]
    max_boxes: int

    def __len__(self) -> int:
        return len(self.names)


def scan_split(
    root,
    names: Sequence[str],
    *,
    pad_multiple: int = 32,
    square_xy: bool = False,
    pad_shape: Sequence[int] | None = None,
    max_boxes: int = 0,
) -> SplitInfo:
    """Reads every scene's grid shape and box count (cheaply) and fixes the batch geometry.

    ``pad_shape`` (W, L, H), when given, must fit every scene; ``max_boxes > 0`` likewise.

    Raises:
      DatasetError / MissingFileError: an empty split, a missing or unreadable scene, or a
        fixed shape / capacity too small for some scene (naming it).
    """
    root = Path(root)
    names = tuple(str(n) for n in names)
    if not names:
        raise DatasetError(f"{root}: the split has no scenes")
    shapes = tuple(scene_grid_shape(root, n) for n in names)
    counts = tuple(scene_box_count(root, n) for n in names)
    if pad_shape:
        fixed = tuple(int(v) for v in pad_shape)
        for n, s in zip(names, shapes):
            if any(a > b for a, b in zip(s, fixed)):
                raise DatasetError(f"scene {n}: grid {s} does not fit config.data.pad_shape {fixed}")
        if square_xy and fixed[0] != fixed[1]:
            raise DatasetError(f"config.data.pad_shape {fixed} must have W == L for rot90 augmentation")
    else:
        fixed = padded_shape(shapes, multiple=pad_multiple, square_xy=square_xy)
    capacity = max(1, max(counts))
    if max_boxes > 0:
        if max_boxes < capacity:
            worst = names[int(np.argmax(counts))]
            raise DatasetError(
                f"scene {worst} has {capacity} boxes, more than config.data.max_boxes={max_boxes}")
        capacity = int(max_boxes)
    return SplitInfo(root, names, shapes, counts, tuple(int(v) for v in fixed), capacity)


def load_split_names(root, split_file: str, split: str) -> list[str]:
    """Scene names of ``split`` ("train", "val" or "test") of the resolved split file."""
    splits = load_split(resolve_split_file(root, split_file))
    if split not in splits:
        raise DatasetError(f"unknown split {split!r}; expected one of {', '.join(splits)}")
    return splits[split]


# ------------------------------------------------------------------------------ order


def epoch_permutation(seed: int, epoch: int, num_scenes: int) -> np.ndarray:
    """(num_scenes,) int64: the visiting order of epoch ``epoch`` (seeded by (seed, epoch))."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)]))
    return rng.permutation(int(num_scenes))


def steps_per_epoch(num_scenes: int, global_batch: int) -> int:
    """Full batches per epoch. Raises ValueError if the split is smaller than one batch."""
    if num_scenes < global_batch:
        raise ValueError(
            f"the train split has {num_scenes} scenes, fewer than the global batch size "
            f"{global_batch} (config.train.batch_size)"
        )
    return num_scenes // global_batch


def global_batch_indices(step: int, *, seed: int, num_scenes: int, global_batch: int) -> np.ndarray:
    """(global_batch,) scene indices of train step ``step`` (0-based)."""
    per_epoch = steps_per_epoch(num_scenes, global_batch)
    epoch, position = divmod(int(step), per_epoch)
    order = epoch_permutation(seed, epoch, num_scenes)
    return order[position * global_batch:(position + 1) * global_batch]


def check_batch_geometry(global_batch: int, process_count: int, local_devices: int) -> int:
    """Scenes per device. Raises ValueError unless B divides evenly over P x D devices."""
    devices = process_count * local_devices
    if global_batch < 1 or global_batch % devices:
        raise ValueError(
            f"config.train.batch_size={global_batch} must be a positive multiple of the "
            f"{devices} devices ({process_count} process(es) x {local_devices} local device(s))"
        )
    return global_batch // devices


# ---------------------------------------------------------------------------- loading


class SceneSource:
    """Loads one scene as (grid (W, L, H, 4) float32 R, G, B, alpha, boxes (N, 7) voxels).

    Keeps up to ``cache_size`` loaded scenes in memory (least recently used dropped first).
    With ``categories`` (the vocabulary, module doc) `labels` gives the boxes' category ids.
    """

    def __init__(self, root, *, density: str | None = None, cache_size: int = 0,
                 categories: Sequence[str] = ()):
        self.root = Path(root)
        self.density = density or None
        self.cache_size = int(cache_size)
        self.categories = tuple(categories)
        self._ids = {name: i + 1 for i, name in enumerate(self.categories)}
        self._cache: collections.OrderedDict[str, tuple[np.ndarray, np.ndarray]] = collections.OrderedDict()
        self._labels: dict[str, np.ndarray] = {}

    def labels(self, name: str) -> np.ndarray:
        """(N,) int32 category ids of the scene's boxes (module doc); all -1 without a labels file."""
        if name not in self._labels:
            self._labels[name] = self._category_ids(load_scene(self.root, name, density=self.density))
        return self._labels[name]

    def _category_ids(self, scene) -> np.ndarray:
        if scene.categories is None:
            return np.full(len(scene.boxes), -1, np.int32)
        unknown = sorted(set(scene.categories) - set(self._ids))
        if unknown:
            raise DatasetError(f"{labels_path(self.root, scene.name)}: categories {unknown} are not in "
                               f"the config's vocabulary (rcnn.categories: {list(self.categories)})")
        return np.asarray([self._ids[c] for c in scene.categories], np.int32)

    def load(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        scene = load_scene(self.root, name, density=self.density)
        if self.categories:
            self._labels[name] = self._category_ids(scene)
        item = (scene.grid(), scene.boxes)
        if self.cache_size > 0:
            self._cache[name] = item
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return item


def _shard(array: np.ndarray, devices: int) -> np.ndarray:
    return array.reshape((devices, array.shape[0] // devices) + array.shape[1:])


def make_host_batch(
    source: SceneSource,
    info: SplitInfo,
    indices: Sequence[int],
    positions: Sequence[int],
    *,
    local_devices: int,
    valid: Sequence[bool] | None = None,
) -> HostBatch:
    """Loads scenes ``info.names[indices]``, pads them to the run's shape, shards over devices.

    ``positions`` are the scenes' places in the global batch (``index``); ``valid`` False
    marks filler scenes (their arrays are loaded like the others and masked out later).
    """
    names = [info.names[i] for i in indices]
    items = [(*source.load(n), n) for n in names]
    batch = pad_batch(items, buckets=[info.pad_shape], max_boxes=info.max_boxes)
    valid = np.ones(len(names), bool) if valid is None else np.asarray(valid, bool)
    arrays = dict(batch.arrays())
    arrays["index"] = np.asarray(positions, np.int32)
    arrays["valid"] = valid
    if source.categories:
        labels = np.full(arrays["box_mask"].shape, -1, np.int32)
        for i, n in enumerate(names):
            ids = source.labels(n)
            labels[i, :len(ids)] = ids
        arrays["labels"] = labels
    arrays = {k: _shard(v, local_devices) for k, v in arrays.items()}
    shown = [n if ok else "" for n, ok in zip(names, valid)]
    per = len(names) // local_devices
    return HostBatch(arrays, tuple(tuple(shown[d * per:(d + 1) * per]) for d in range(local_devices)))


class TrainBatches:
    """Train batches of this process for steps ``start, start + 1, ...`` (module docstring).

    Iterating yields ``(step, HostBatch)``; up to ``prefetch`` batches are loaded ahead in
    ``workers`` background threads (NumPy's decompression releases the GIL).
    """

    def __init__(
        self,
        source: SceneSource,
        info: SplitInfo,
        *,
        seed: int,
        global_batch: int,
        process_index: int,
        process_count: int,
        local_devices: int,
        prefetch: int = 2,
        workers: int = 2,
    ):
        self.source, self.info, self.seed = source, info, int(seed)
        self.global_batch = int(global_batch)
        self.per_device = check_batch_geometry(global_batch, process_count, local_devices)
        self.steps_per_epoch = steps_per_epoch(len(info), global_batch)
        per_process = self.global_batch // process_count
        self._slice = slice(process_index * per_process, (process_index + 1) * per_process)
        self.local_devices = local_devices
        self.prefetch = max(0, int(prefetch))
        self.workers = max(1, int(workers))

    def batch(self, step: int) -> HostBatch:
        order = global_batch_indices(step, seed=self.seed, num_scenes=len(self.info),
                                     global_batch=self.global_batch)
        positions = np.arange(self.global_batch)[self._slice]
        return make_host_batch(self.source, self.info, order[self._slice], positions,
                               local_devices=self.local_devices)

    def iterate(self, start: int, stop: int) -> Iterator[tuple[int, HostBatch]]:
        """Batches of steps ``start .. stop - 1``."""
        if self.prefetch == 0:
            for step in range(start, stop):
                yield step, self.batch(step)
            return
        with concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix="nerfrpn-input") as pool:
            pending: collections.deque = collections.deque()
            next_step = start
            try:
                for step in range(start, stop):
                    while next_step < stop and len(pending) <= self.prefetch:
                        pending.append(pool.submit(self.batch, next_step))
                        next_step += 1
                    yield step, pending.popleft().result()
            finally:
                for future in pending:
                    future.cancel()


def eval_batches(
    source: SceneSource, info: SplitInfo, *, local_devices: int, per_device: int = 1
) -> Iterator[HostBatch]:
    """The whole split, in order, in batches of ``local_devices x per_device`` scenes; the last
    batch is completed with copies of the first scene marked ``valid = False``."""
    size = local_devices * per_device
    n = len(info)
    for start in range(0, n, size):
        indices = list(range(start, min(start + size, n)))
        valid = [True] * len(indices) + [False] * (size - len(indices))
        indices += [0] * (size - len(indices))
        yield make_host_batch(source, info, indices, range(size), local_devices=local_devices, valid=valid)
