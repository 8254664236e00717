"""Read access to a dataset directory (local path or fsspec URL): descriptor, manifest, episode index,
statistics, and frames/arrays of any episode through the shard readers."""

from __future__ import annotations

import json
from functools import cached_property
from typing import Any

import numpy as np

from pipeline import SCHEMA_VERSION
from pipeline.fsutil import SHARD_NAME, join, member, open_fs
from pipeline.schema import (
    DESCRIPTOR_FILE,
    EPISODES_FILE,
    MANIFEST_FILE,
    STATS_FILE,
    DatasetSpec,
    FormatError,
    load_json,
)
from pipeline.shards import ShardReader, decode_depth, decode_image


class ShardedDataset:
    """A complete dataset directory. Shard readers open lazily (one per shard, per process)."""

    def __init__(self, root: str):
        self.root = str(root)
        self.fs, self.path = open_fs(root)
        self.descriptor = load_json(join(self.path, DESCRIPTOR_FILE), self.fs)
        if self.descriptor.get("schema_version") != SCHEMA_VERSION:
            raise FormatError(
                f"{self.root}/{DESCRIPTOR_FILE}: schema_version {self.descriptor.get('schema_version')}, "
                f"this reader understands {SCHEMA_VERSION}"
            )
        self.spec = DatasetSpec.from_json(self.descriptor["spec"])
        self.encoding = self.descriptor["image_encoding"]
        self.manifest = load_json(join(self.path, MANIFEST_FILE), self.fs)
        self.stats = load_json(join(self.path, STATS_FILE), self.fs)
        self.episodes = self._load_episodes()
        self._check_names()
        self.lengths = np.array([e["length"] for e in self.episodes], dtype=np.int64)
        self._readers: dict[str, ShardReader] = {}

    def _load_episodes(self) -> list[dict[str, Any]]:
        path = join(self.path, EPISODES_FILE)
        opener = self.fs.open if self.fs is not None else open
        try:
            with opener(path, "rb") as f:
                lines = f.read().decode().splitlines()
        except FileNotFoundError:
            raise FormatError(f"{path}: missing") from None
        episodes = []
        for i, line in enumerate(lines):
            try:
                episodes.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise FormatError(f"{path}: line {i + 1} is not JSON ({e})") from e
            if episodes[-1]["episode_index"] != i:
                raise FormatError(f"{path}: line {i + 1} has episode_index {episodes[-1]['episode_index']}")
        return episodes

    def _check_names(self) -> None:
        """Every shard name in manifest.json and episodes.jsonl is a name the writer makes, inside the dir."""
        for i, row in enumerate(self.manifest.get("shards", [])):
            member(
                self.path,
                row.get("file"),
                SHARD_NAME,
                f"{join(self.path, MANIFEST_FILE)} shards[{i}].file",
                self.fs,
            )
        for ep in self.episodes:
            member(
                self.path,
                ep.get("shard"),
                SHARD_NAME,
                f"{join(self.path, EPISODES_FILE)} line {ep['episode_index'] + 1} 'shard'",
                self.fs,
            )

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_readers"] = {}
        return state

    @property
    def num_frames(self) -> int:
        return int(self.lengths.sum())

    @cached_property
    def view_names(self) -> list[str]:
        return [v.name for v in self.spec.views]

    def reader(self, shard: str) -> ShardReader:
        r = self._readers.get(shard)
        if r is None:
            r = self._readers[shard] = ShardReader(join(self.path, shard), self.fs)
        return r

    def _locate(self, episode_index: int):
        ep = self.episodes[episode_index]
        reader = self.reader(ep["shard"])
        return ep, reader, reader.episodes[ep["position"]]

    def arrays(self, episode_index: int) -> tuple[np.ndarray, np.ndarray]:
        """(state [T, Ds], action [T, Da]) of one episode (read-only views of the shard's array block)."""
        _, _, arrs = self._locate(episode_index)
        return arrs.state, arrs.action

    def frame(self, episode_index: int, view: str, t: int) -> np.ndarray:
        """Decoded uint8 RGB [H, W, 3] image of one view at step t."""
        return self.decode_frame(episode_index, view, t, self.frame_bytes(episode_index, view, t))

    def decode_frame(
        self, episode_index: int, view: str, t: int, data: bytes, out: np.ndarray | None = None
    ) -> np.ndarray:
        """`frame_bytes(...)` -> uint8 RGB [H, W, 3] (into `out` when given: a C-contiguous [H, W, 3] uint8
        slot); touches no file, so threads may decode in parallel (the shard readers' file handles are not
        thread-safe: read the bytes on one thread)."""
        v = self.spec.view(view)
        try:
            return decode_image(data, self.encoding, v.height, v.width, out)
        except ValueError as e:
            ep, reader, _ = self._locate(episode_index)
            raise FormatError(f"{reader.path}: episode {ep['key']}: images.{view} frame {t}: {e}") from e

    def depth(self, episode_index: int, view: str, t: int) -> np.ndarray:
        """Ground-truth depth of one view at step t: float32 [H, W] metres, NaN where there is none (views
        with `ViewSpec.depth`, e.g. `pipeline ingest robosuite --depth`)."""
        v = self.spec.view(view)
        ep, reader, arrs = self._locate(episode_index)
        if view not in arrs.depth_offsets:
            with_depth = [x.name for x in self.spec.views if x.depth]
            raise FormatError(f"{self.root}: view {view} has no depth (views with depth: {with_depth})")
        try:
            return decode_depth(reader.depth_bytes(ep["position"], view, t), v.height, v.width)
        except ValueError as e:
            raise FormatError(f"{reader.path}: episode {ep['key']}: depth.{view} frame {t}: {e}") from e

    def frame_bytes(self, episode_index: int, view: str, t: int) -> bytes:
        ep, reader, _ = self._locate(episode_index)
        return reader.frame_bytes(ep["position"], view, t)
