"""Seeded data order, process / device sharding, fixed batch geometry, loading errors."""

from __future__ import annotations

import numpy as np
import pytest

from nerfrpn_jax.data.layout import DatasetError, MissingFileError, load_split
from nerfrpn_jax.train import input_pipeline as ip


def test_epoch_permutations_are_seeded_and_differ_between_epochs():
    a = ip.epoch_permutation(7, 0, 50)
    assert sorted(a.tolist()) == list(range(50))
    np.testing.assert_array_equal(a, ip.epoch_permutation(7, 0, 50))
    assert not np.array_equal(a, ip.epoch_permutation(7, 1, 50))
    assert not np.array_equal(a, ip.epoch_permutation(8, 0, 50))


def test_global_batches_cover_each_epoch_once_and_drop_the_remainder():
    n, b = 11, 3  # 3 full batches per epoch, 2 scenes left over
    assert ip.steps_per_epoch(n, b) == 3
    for epoch in range(2):
        seen = np.concatenate([ip.global_batch_indices(epoch * 3 + k, seed=1, num_scenes=n, global_batch=b)
                               for k in range(3)])
        np.testing.assert_array_equal(seen, ip.epoch_permutation(1, epoch, n)[:9])
    with pytest.raises(ValueError, match="fewer than the global batch size"):
        ip.steps_per_epoch(2, 4)


def test_batch_geometry_must_divide_over_all_devices():
    assert ip.check_batch_geometry(8, 2, 2) == 2
    with pytest.raises(ValueError, match="multiple of the 4 devices"):
        ip.check_batch_geometry(6, 2, 2)


def test_scan_split_fixes_one_shape_and_box_capacity(synth_root):
    split = load_split(synth_root / "synth_split.npz")
    names = split["train"] + split["val"]
    info = ip.scan_split(synth_root, names, square_xy=True)
    assert info.pad_shape[0] == info.pad_shape[1] and all(s % 32 == 0 for s in info.pad_shape)
    for shape in info.shapes:
        assert all(a <= b for a, b in zip(shape, info.pad_shape))
    assert info.max_boxes == max(info.box_counts) >= 1
    assert ip.scan_split(synth_root, names, max_boxes=64).max_boxes == 64
    with pytest.raises(DatasetError, match="more than config.data.max_boxes=1"):
        ip.scan_split(synth_root, names, max_boxes=1)
    with pytest.raises(DatasetError, match="does not fit config.data.pad_shape"):
        ip.scan_split(synth_root, names, pad_shape=(8, 8, 8))
    with pytest.raises(MissingFileError, match="features file not found"):
        ip.scan_split(synth_root, ["no_such_scene"])


def test_resolve_split_file(synth_root, tmp_path):
    assert ip.resolve_split_file(synth_root).name == "synth_split.npz"
    assert ip.resolve_split_file(synth_root, "synth_split.npz") == synth_root / "synth_split.npz"
    with pytest.raises(MissingFileError, match="expected exactly one"):
        ip.resolve_split_file(tmp_path)
    with pytest.raises(MissingFileError, match="not found"):
        ip.resolve_split_file(synth_root, "other_split.npz")


def test_process_and_device_shards_reassemble_the_global_batch(synth_root):
    names = load_split(synth_root / "synth_split.npz")["train"]
    info = ip.scan_split(synth_root, names * 2)  # 4 entries: two copies of each train scene
    source = ip.SceneSource(synth_root, cache_size=8)
    whole = ip.TrainBatches(source, info, seed=3, global_batch=4, process_index=0, process_count=1,
                            local_devices=1, prefetch=0).batch(5)
    parts = [ip.TrainBatches(source, info, seed=3, global_batch=4, process_index=p, process_count=2,
                             local_devices=2, prefetch=0).batch(5) for p in range(2)]
    for key in ("grid", "boxes", "box_mask", "mask", "sizes", "index"):
        glued = np.concatenate([p.arrays[key].reshape((-1,) + p.arrays[key].shape[2:]) for p in parts])
        np.testing.assert_array_equal(glued, whole.arrays[key][0])
    assert whole.arrays["index"][0].tolist() == [0, 1, 2, 3]
    assert [n for p in parts for n in p.flat_names()] == whole.flat_names()
    order = ip.global_batch_indices(5, seed=3, num_scenes=4, global_batch=4)
    assert whole.flat_names() == [info.names[i] for i in order]


def test_prefetching_iterator_yields_the_same_batches(synth_root):
    names = load_split(synth_root / "synth_split.npz")["train"]
    info = ip.scan_split(synth_root, names)
    source = ip.SceneSource(synth_root)
    def make(prefetch):
        return ip.TrainBatches(source, info, seed=0, global_batch=2, process_index=0, process_count=1,
                               local_devices=1, prefetch=prefetch)

    eager = list(make(0).iterate(2, 5))
    ahead = list(make(2).iterate(2, 5))
    assert [s for s, _ in ahead] == [2, 3, 4]
    for (_, a), (_, b) in zip(eager, ahead):
        assert a.names == b.names
        np.testing.assert_array_equal(a.arrays["grid"], b.arrays["grid"])


def test_eval_batches_cover_the_split_once_with_fillers(synth_root):
    split = load_split(synth_root / "synth_split.npz")
    names = split["train"] + split["val"]  # 3 scenes
    info = ip.scan_split(synth_root, names)
    batches = list(ip.eval_batches(ip.SceneSource(synth_root), info, local_devices=2, per_device=1))
    assert len(batches) == 2
    assert [n for b in batches for n in b.flat_names()] == names
    assert batches[-1].arrays["valid"].reshape(-1).tolist() == [True, False]
