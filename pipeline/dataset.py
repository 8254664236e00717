"""Read access to a dataset directory (local path or fsspec URL): descriptor, manifest, episode index,
statistics, and frames/arrays/cameras/frame times of any episode through the shard readers.

Opening checks the episode index against the shard footers (every row's shard, position, key and length), so a
dataset whose episodes.jsonl disagrees with its shards is refused at open with a FormatError naming the file,
the episode and the key, not at the first read that runs past a shorter episode. That reads each shard's
footer once (its tail and footer: two ranged reads, on a few threads for remote filesystems).
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property
from typing import Any

import numpy as np

from pipeline import SCHEMA_VERSION
from pipeline.fsutil import SHARD_NAME, RangedFile, join, member, open_fs
from pipeline.schema import (
    DESCRIPTOR_FILE,
    EPISODES_FILE,
    MANIFEST_FILE,
    STATS_FILE,
    DatasetSpec,
    FormatError,
    load_json,
)
from pipeline.shards import ShardReader, decode_depth, decode_image, read_footer
from pipeline.sources.base import Camera

FOOTER_THREADS = 16  # footers read at once when a dataset opens (remote filesystems: one request each)


class ShardedDataset:
    """A complete dataset directory. Shard readers open lazily (one per shard, per process)."""

    def __init__(self, root: str, check_index: bool = True):
        """`check_index=False` skips the index-vs-footers check at open (`pipeline verify` runs it itself and
        reports every problem instead of the first)."""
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
        if check_index:
            problems = self.index_problems(self.read_footers())
            if problems:
                raise FormatError(problems[0])

    def read_footers(self) -> dict[str, dict[str, Any] | FormatError]:
        """shard name -> its checked footer (pipeline.shards.read_footer), or the FormatError that refused it,
        for every shard the index names."""

        def load(shard: str) -> dict[str, Any] | FormatError:
            path = join(self.path, shard)
            file = RangedFile(path, self.fs)
            try:
                return read_footer(file, path)[0]
            except FormatError as e:
                return e
            finally:
                file.close()

        shards = list(dict.fromkeys(str(e["shard"]) for e in self.episodes))
        if not shards:
            return {}
        with ThreadPoolExecutor(min(FOOTER_THREADS, len(shards))) as pool:
            return dict(zip(shards, pool.map(load, shards), strict=True))

    def index_problems(self, footers: dict[str, dict[str, Any] | FormatError]) -> list[str]:
        """Every disagreement between episodes.jsonl and the shard footers (a refused footer counts once)."""
        path = join(self.path, EPISODES_FILE)
        problems = [str(f) for f in footers.values() if isinstance(f, FormatError)]
        declared = {
            "depth_views": [v.name for v in self.spec.views if v.depth],
            "intrinsics_views": [v.name for v in self.spec.views if v.intrinsics],
            "extrinsics_views": [v.name for v in self.spec.views if v.extrinsics],
            "timestamps": self.spec.timestamps,
        }
        for shard, footer in footers.items():
            if not isinstance(footer, dict):
                continue
            for key, want in declared.items():
                have = footer.get(key, False if key == "timestamps" else [])
                if (sorted(have) if isinstance(have, list) else have) != (
                    sorted(want) if isinstance(want, list) else want
                ):
                    problems.append(
                        f"{join(self.path, shard)}: footer key {key!r}: {have!r}, but "
                        f"{join(self.path, DESCRIPTOR_FILE)} declares {want!r}"
                    )
        for ep in self.episodes:
            held_by = footers.get(ep["shard"])
            if not isinstance(held_by, dict):
                continue
            where = f"{path} line {ep['episode_index'] + 1} (episode {ep['episode_index']})"
            held = held_by["episodes"]
            position = ep.get("position")
            if not (isinstance(position, int) and 0 <= position < len(held)):
                problems.append(
                    f"{where}: key 'position': {position!r}, but {ep['shard']} holds {len(held)} episodes"
                )
                continue
            meta = held[position]
            for key in ("key", "length"):
                if ep.get(key) != meta[key]:
                    problems.append(
                        f"{where}: key {key!r}: {ep.get(key)!r}, but {ep['shard']} episode {position} has "
                        f"{meta[key]!r}"
                    )
        return problems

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

    def timestamps(self, episode_index: int) -> np.ndarray | None:
        """Every frame's time of one episode, int64 [T] nanoseconds (docs/format.md "Frame times"; a read-only
        view), or None when the dataset has no frame times (`spec.timestamps`)."""
        _, _, arrs = self._locate(episode_index)
        return arrs.timestamps

    def camera(self, episode_index: int, view: str) -> Camera | None:
        """One view's per-frame camera over a whole episode (docs/format.md "Cameras"): intrinsics float64
        [T, 4] = fx, fy, cx, cy of the stored image, extrinsics float64 [T, 4, 4] camera-to-world (OpenCV
        axes), read-only views; a part the dataset lacks is None, and None when the view has no camera.
        KeyError for a view the dataset does not have."""
        self.spec.view(view)
        _, _, arrs = self._locate(episode_index)
        return arrs.cameras.get(view)
