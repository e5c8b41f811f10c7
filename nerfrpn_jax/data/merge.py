"""Merging datasets of the released layout into one root: mixed training sets.

`merge_datasets(out, sources)` puts every scene of every source into ``out`` (features/,
obb/, and aabb/ and labels/ where the source has them) as symbolic links to the source files,
or copies with ``copy=True``, under ``<prefix><name>``, and writes ``out/merged_split.npz``.
Each scene keeps the split its source's split file gives it, or all of a source's scenes go to
one split (``MergeSource.split``, for a folder of scenes without a split file).

Oversampling: ``repeat = k`` lists every train scene of that source k times, the copies named
``<prefix><name>_r1 ... _r{k-1}`` (links to the same files), so that a small source (e.g. a
few NeRF-sampled rooms among hundreds of oracle grids) is drawn k times as often. Val and test
scenes are never repeated.

Source spec (`parse_source`, the CLI's ``--source``): ``DIR[,key=value...]`` with keys
``prefix``, ``split_file``, ``split`` (train, val or test) and ``repeat``, e.g.
``runs/nerf_rooms,prefix=nerf_,split=train,repeat=4``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

from nerfrpn_jax.data import layout

MERGED_SPLIT = "merged_split.npz"


@dataclasses.dataclass(frozen=True)
class MergeSource:
    """Attributes:
      root: dataset directory in the released layout.
      prefix: prepended to every scene name of this source in the merged root.
      split_file: the source's split file ("" = the only *_split.npz in root).
      split: "" to keep the split file's splits; "train", "val" or "test" to put every scene
        of ``root/features`` there (no split file needed).
      repeat: times each train scene is listed (>= 1).
    """

    root: str
    prefix: str = ""
    split_file: str = ""
    split: str = ""
    repeat: int = 1

    def __post_init__(self):
        if self.split and self.split not in layout.SPLITS:
            raise layout.DatasetError(f"merge source {self.root}: split must be one of {layout.SPLITS}, found {self.split!r}")
        if self.split and self.split_file:
            raise layout.DatasetError(f"merge source {self.root}: give split or split_file, not both")
        if int(self.repeat) < 1:
            raise layout.DatasetError(f"merge source {self.root}: repeat must be >= 1, found {self.repeat}")

    def splits(self) -> dict[str, list[str]]:
        """Scene names per split (train, val, test) of this source."""
        if self.split:
            return {s: (layout.list_scenes(self.root) if s == self.split else []) for s in layout.SPLITS}
        return layout.load_split(layout.resolve_split_file(self.root, self.split_file))


def parse_source(spec: str) -> MergeSource:
    """``DIR[,key=value...]`` -> `MergeSource` (module doc). Raises DatasetError naming the bad part."""
    root, *options = spec.split(",")
    if not root:
        raise layout.DatasetError(f"--source {spec!r}: no directory")
    kwargs = {}
    fields = {f.name for f in dataclasses.fields(MergeSource)} - {"root"}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or key not in fields:
            raise layout.DatasetError(f"--source {spec!r}: expected key=value with key in {sorted(fields)}, found {option!r}")
        kwargs[key] = int(value) if key == "repeat" else value
    return MergeSource(root, **kwargs)


def _place(src: Path, dst: Path, copy: bool) -> None:
    if copy:
        shutil.copy2(src, dst)
    else:
        os.symlink(src.resolve(), dst)


def merge_datasets(out, sources: Sequence[MergeSource], *, copy: bool = False) -> dict:
    """Builds the merged root (module doc).

    Returns:
      summary dict: out, split_file, scenes per split (repeats included), and per source its
      root and scene counts.

    Raises:
      layout.DatasetError / MissingFileError: a source scene without features or obb file, a
        name that two sources give (use prefixes), or ``out`` already holding one of the files.
    """
    out = Path(out)
    plan: dict[str, tuple[MergeSource, str]] = {}  # merged name -> (source, source name)
    merged = {s: [] for s in layout.SPLITS}
    per_source = []
    for source in sources:
        counts = {}
        for split, names in source.splits().items():
            counts[split] = len(names)
            for name in names:
                copies = [f"{source.prefix}{name}"]
                if split == "train":
                    copies += [f"{source.prefix}{name}_r{i}" for i in range(1, int(source.repeat))]
                for new in copies:
                    layout.check_scene_name(new)
                    if new in plan:
                        raise layout.DatasetError(
                            f"scene {new!r} comes from both {plan[new][0].root} and {source.root}; give the "
                            "sources different prefixes")
                    plan[new] = (source, name)
                    merged[split].append(new)
        per_source.append({"root": str(source.root), "scenes": counts, "repeat": int(source.repeat)})

    getters = {"features": (layout.features_path, True), "obb": (layout.obb_path, True),
               "aabb": (layout.aabb_path, False), "labels": (layout.labels_path, False)}
    for new, (source, name) in plan.items():
        for kind, (path_of, required) in getters.items():
            src = path_of(source.root, name)
            if not src.is_file():
                if required:
                    raise layout.MissingFileError(f"{source.root}: scene {name}: {kind} file {src} not found")
                continue
            dst = path_of(out, new)
            if dst.exists() or dst.is_symlink():
                raise layout.DatasetError(f"{dst} already exists; merge into an empty directory")
            dst.parent.mkdir(parents=True, exist_ok=True)
            _place(src, dst, copy)
    split_path = layout.save_split(out / MERGED_SPLIT, merged["train"], merged["val"], merged["test"])
    return {"out": str(out), "split_file": str(split_path),
            "scenes": {s: len(v) for s, v in merged.items()}, "sources": per_source}
