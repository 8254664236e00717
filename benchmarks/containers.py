"""The three candidate containers of bench_container.py, each as (write, open, read_window).

Every container holds the same pre-encoded JPEG bytes (two views) and float32 state/action arrays of the
same episodes; `read_window(episode, t, horizon)` returns the raw bytes of every view at t, state[t] and the
action chunk t .. t+T-1 (clamped at the episode end). Decoding is identical for all three, so it is left
out: these numbers isolate what the container costs.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class EncodedEpisode:
    jpegs: dict[str, list[bytes]]  # view -> T JPEG frames
    state: np.ndarray  # float32 [T, Ds]
    action: np.ndarray  # float32 [T, Da]


def fsync_tree(path: Path) -> None:
    """Make a written container durable like ShardWriter.close() does (fsync every file), so that write
    throughputs compare like with like."""
    for f in [p for p in path.rglob("*") if p.is_file()] if path.is_dir() else [path]:
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def chunk_indices(length: int, t: int, horizon: int) -> np.ndarray:
    return np.minimum(np.arange(t, t + horizon), length - 1)  # [T]


# --- (a) our flat file + footer (pipeline.shards) ---------------------------------------------------------


def write_flat(path: Path, episodes: list[EncodedEpisode], views: list[str]) -> None:
    from pipeline.shards import ShardWriter

    tmp = path.with_name(path.name + ".tmp")
    writer = ShardWriter(tmp, views, "jpeg", 95)
    for i, ep in enumerate(episodes):
        writer.add_episode(f"ep{i}", ep.jpegs, ep.state, ep.action)
    writer.close()
    os.replace(tmp, path)


class FlatReader:
    def __init__(self, path: Path, views: list[str]):
        from pipeline.shards import ShardReader

        self.reader, self.views = ShardReader(str(path)), views

    def read_window(self, episode: int, t: int, horizon: int):
        arrays = self.reader.episodes[episode]
        idx = chunk_indices(len(arrays.action), t, horizon)
        images = [self.reader.frame_bytes(episode, v, t) for v in self.views]
        return images, arrays.state[t].copy(), arrays.action[idx]


class FlatMmapReader:
    """The same flat file read through mmap: the footer's offsets, then memoryview slices (no syscalls)."""

    def __init__(self, path: Path, views: list[str]):
        import mmap

        from pipeline.shards import ShardReader

        self.reader, self.views = ShardReader(str(path)), views
        with open(path, "rb") as f:
            self.map = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))

    def read_window(self, episode: int, t: int, horizon: int):
        arrays = self.reader.episodes[episode]
        idx = chunk_indices(len(arrays.action), t, horizon)
        images = []
        for v in self.views:
            offsets = arrays.frame_offsets[v]
            images.append(bytes(self.map[int(offsets[t]) : int(offsets[t + 1])]))
        return images, arrays.state[t].copy(), arrays.action[idx]


# --- (b) Arrow IPC file, one row per frame, one record batch per episode, memory-mapped -------------------


def write_arrow(path: Path, episodes: list[EncodedEpisode], views: list[str]) -> None:
    import pyarrow as pa

    state_dim, action_dim = episodes[0].state.shape[1], episodes[0].action.shape[1]
    schema = pa.schema(
        [
            ("episode_index", pa.int32()),
            ("frame_index", pa.int32()),
            ("observation.state", pa.list_(pa.float32(), state_dim)),
            ("action", pa.list_(pa.float32(), action_dim)),
            *[(f"observation.images.{v}", pa.binary()) for v in views],
        ]
    )
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, schema) as writer:
        for i, ep in enumerate(episodes):
            n = len(ep.action)
            cols = [
                pa.array(np.full(n, i, np.int32)),
                pa.array(np.arange(n, dtype=np.int32)),
                pa.FixedSizeListArray.from_arrays(pa.array(ep.state.reshape(-1)), state_dim),
                pa.FixedSizeListArray.from_arrays(pa.array(ep.action.reshape(-1)), action_dim),
                *[pa.array(ep.jpegs[v], pa.binary()) for v in views],
            ]
            writer.write_batch(pa.record_batch(cols, schema=schema))
    fsync_tree(path)


class ArrowReader:
    """Memory-mapped, zero-copy: numpy views on each batch's value/offset buffers (Arrow's fastest path)."""

    def __init__(self, path: Path, views: list[str]):
        import pyarrow as pa

        self.views = views
        self.file = pa.ipc.open_file(pa.memory_map(str(path), "r"))
        self.batches = []
        for i in range(self.file.num_record_batches):
            rb = self.file.get_batch(i)
            state = rb.column("observation.state")
            action = rb.column("action")
            images = {}
            for v in views:
                col = rb.column(f"observation.images.{v}")
                _, offsets, data = col.buffers()
                images[v] = (np.frombuffer(offsets, np.int32)[col.offset :], memoryview(data))
            self.batches.append(
                (
                    state.values.to_numpy(zero_copy_only=True).reshape(len(rb), state.type.list_size),
                    action.values.to_numpy(zero_copy_only=True).reshape(len(rb), action.type.list_size),
                    images,
                )
            )

    def read_window(self, episode: int, t: int, horizon: int):
        state, action, images = self.batches[episode]
        idx = chunk_indices(len(action), t, horizon)
        frames = []
        for v in self.views:
            offsets, data = images[v]
            frames.append(bytes(data[offsets[t] : offsets[t + 1]]))
        return frames, state[t].copy(), action[idx]


# --- (c) Zarr v3: one array per feature, one chunk per image frame (optionally sharded per episode) --------


def write_zarr(path: Path, episodes: list[EncodedEpisode], views: list[str], sharded: bool) -> None:
    import zarr
    from zarr.storage import LocalStore

    lengths = [len(ep.action) for ep in episodes]
    total = sum(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    shard = (max(lengths),) if sharded else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # VariableLengthBytes has no ratified v3 spec yet (zarr warns)
        group = zarr.open_group(LocalStore(str(path)), mode="w")
        group.attrs["episode_starts"] = starts.tolist()
        for v in views:
            arr = group.create_array(
                f"images/{v}",
                shape=(total,),
                chunks=(1,),
                shards=shard,
                dtype=zarr.dtype.VariableLengthBytes(),
                compressors=None,
            )
            arr[:] = np.array([b for ep in episodes for b in ep.jpegs[v]], dtype=object)
        for name, dim in (("state", episodes[0].state.shape[1]), ("action", episodes[0].action.shape[1])):
            arr = group.create_array(name, shape=(total, dim), chunks=(max(lengths), dim), dtype="float32")
            arr[:] = np.concatenate([getattr(ep, name) for ep in episodes])
    fsync_tree(path)


class ZarrReader:
    def __init__(self, path: Path, views: list[str]):
        import zarr
        from zarr.storage import LocalStore

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.group = zarr.open_group(LocalStore(str(path), read_only=True), mode="r")
            self.images = {v: self.group[f"images/{v}"] for v in views}
        self.state, self.action = self.group["state"], self.group["action"]
        self.starts = np.asarray(self.group.attrs["episode_starts"])
        self.views = views

    def read_window(self, episode: int, t: int, horizon: int):
        start, end = int(self.starts[episode]), int(self.starts[episode + 1])
        row = start + t
        frames = [
            self.images[v][row : row + 1][0] for v in self.views
        ]  # bytes (a scalar index gives a 0-d array)
        last = min(row + horizon, end)
        action = self.action[row:last]  # [<=T, Da], one chunk read
        if len(action) < horizon:
            action = np.concatenate([action, np.repeat(action[-1:], horizon - len(action), 0)])
        return frames, self.state[row], action


CONTAINERS = {
    "flat": ("flat file + JSON footer (ours)", write_flat, FlatReader, ".gwms"),
    "flat-mmap": ("flat file + JSON footer, read via mmap", write_flat, FlatMmapReader, ".gwms"),
    "arrow": ("Arrow IPC, memory-mapped", write_arrow, ArrowReader, ".arrow"),
    "zarr": (
        "Zarr v3, chunk per frame",
        lambda p, e, v: write_zarr(p, e, v, sharded=False),
        ZarrReader,
        ".zarr",
    ),
    "zarr-sharded": (
        "Zarr v3, chunk per frame, sharded per episode",
        lambda p, e, v: write_zarr(p, e, v, sharded=True),
        ZarrReader,
        ".zarr",
    ),
}
