"""Training windows (docs/design.md "A training window") and the distributed, resumable sampler.

One window per (episode, start frame t): every view at t, state at t, actions t .. t+T-1 (steps past the
episode end repeat the last action and are flagged in `action_is_pad`). Only the images at t are read and
decoded. A cache (VGGT-Omega tokens, see pipeline.cache) attaches through `WindowCache`.
"""

from __future__ import annotations

import math
import os
import uuid
import weakref
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import BatchSampler, ConcatDataset, DataLoader, Dataset, Sampler, get_worker_info

from common.contract import ACTION_KEY, STATE_KEY, image_key
from pipeline.dataset import ShardedDataset
from pipeline.schema import FormatError


class WindowCache(Protocol):
    """What the window dataset needs from a token cache."""

    def read_window(self, episode_index: int, frame_index: int, horizon: int) -> dict[str, torch.Tensor]:
        """Return `wm.patch_tokens` [T+1, P, D], `wm.register_tokens` [T, 17, D], `wm.is_pad` bool [T+1]
        for frames t .. t+T of the episode (padded past its end)."""
        ...


class TrainingCache(WindowCache, Protocol):
    """What the trainer checks before using a cache (train.data.check_cache): `pipeline.cache.TokenCache` and
    any stand-in a caller passes to `train.trainer.run(caches=...)`."""

    descriptor: dict[str, Any]  # cache.json: target_view, frame_stride, ... ({} for a stand-in without one)
    episode_lengths: np.ndarray  # frames per episode of the dataset the cache was built from
    layer: int  # the VGGT-Omega aggregator layer of the tokens


class WindowDataset(Dataset):
    """Map-style dataset of training windows over a dataset directory (local path or fsspec URL)."""

    def __init__(
        self,
        root: str | ShardedDataset,
        horizon: int = 8,
        views: list[str] | None = None,
        cache: WindowCache | str | dict[str, WindowCache | str] | None = None,
        episodes: list[int] | None = None,
        decode_threads: int = 1,
        decode_device: str = "cpu",
    ):
        """`decode_threads` > 1 decodes the images of a batch (`__getitems__`, `batch`) on that many threads.
        `decode_device` "cuda[:N]": `batch` decodes the JPEGs of a batch on that GPU (nvJPEG through
        torchvision.io.decode_jpeg, batched) and returns the images there; main process only (num_workers 0:
        CUDA does not survive a fork). "cpu": simplejpeg into the batch buffer (strict: a corrupt JPEG raises)."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.data = root if isinstance(root, ShardedDataset) else ShardedDataset(root)
        self.horizon = horizon
        if decode_threads < 1:
            raise ValueError(f"decode_threads must be >= 1, got {decode_threads}")
        self.decode_threads = decode_threads
        if decode_device != "cpu":
            if not torch.device(decode_device).type == "cuda":
                raise ValueError(f"decode_device must be 'cpu' or a CUDA device, got {decode_device!r}")
            if not torch.cuda.is_available():
                raise ValueError(f"decode_device={decode_device!r}, but no CUDA device is available here")
        self.decode_device = decode_device
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid: int | None = None
        self.views = list(views) if views is not None else self.data.view_names
        for v in self.views:
            self.data.spec.view(v)  # raises on an unknown view
        # One cache (keys wm.<name>) or several by role for the mixed target-view ablation
        # ({"wrist": ..., "third_person": ...} -> keys wm.wrist.<name>, wm.third_person.<name>).
        caches = cache if isinstance(cache, dict) else ({"": cache} if cache is not None else {})
        self.caches = {role: self._open_cache(c) for role, c in caches.items()}
        self.episode_ids = np.arange(len(self.data.episodes)) if episodes is None else np.asarray(episodes)
        lengths = self.data.lengths[self.episode_ids]
        self.starts = np.concatenate([[0], np.cumsum(lengths)])  # window index -> (episode, t)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"window {index} out of range [0, {len(self)})")
        k = int(np.searchsorted(self.starts, index, side="right") - 1)
        return int(self.episode_ids[k]), int(index - self.starts[k])

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: list[int]) -> list[dict[str, Any]]:
        """A batch of windows (torch's DataLoader calls this with the batch's indices): the same items as
        `__getitem__`, with every image of the batch decoded in one pass, on `decode_threads` threads when > 1
        (libjpeg-turbo releases the GIL while it decodes)."""
        items = [self._window(int(i)) for i in indices]
        keys = [image_key(v) for v in self.views]
        jobs = [(item, key) for item in items for key in keys]
        # the bytes on this thread (shard file handles are not thread-safe), the decoding on the pool
        blobs = [(*item[key], self.data.frame_bytes(*item[key])) for item, key in jobs]
        if self.decode_threads > 1 and len(jobs) > 1:
            decoded = list(self._decode_pool().map(lambda blob: self.data.decode_frame(*blob), blobs))
        else:
            decoded = [self.data.decode_frame(*blob) for blob in blobs]
        for (item, key), img in zip(jobs, decoded, strict=True):
            item[key] = torch.from_numpy(img if img.flags.writeable else img.copy())
        return items

    def batch(self, indices: list[int], buffer: torch.Tensor | None = None) -> dict[str, Any]:
        """`collate_windows(self.__getitems__(indices))` built in one pass: the same keys, order, values and
        dtypes, every tensor a view of one byte buffer, the images decoded straight into it (no per-window
        items, tensors or stacking). `buffer` (uint8, >= `batch_nbytes(len(indices))` bytes): build the batch
        in it instead of a new buffer."""
        if not len(indices):
            raise ValueError("batch needs at least one index")
        n, T = len(indices), self.horizon
        located = [self.locate(int(i)) for i in indices]
        cached = [self._cached(ep, t) for ep, t in located]
        on_device = self.decode_device != "cpu"
        views = batch_blocks(self._blocks(located[0][0], cached[0]), n, buffer)
        arrays = {k: b.numpy() for k, b in views.items() if not k.startswith("wm.")}
        state_out, action_out, pad_out = (
            arrays[STATE_KEY],
            arrays[ACTION_KEY],
            arrays["action_is_pad"],
        )
        steps = np.arange(T)
        tasks = []
        for i, (ep, t) in enumerate(located):
            state, action = self.data.arrays(ep)
            length = action.shape[0]
            state_out[i] = state[t]
            action_out[i] = action[np.minimum(steps + t, length - 1)]
            pad_out[i] = steps + t >= length
            tasks.append(self.data.episodes[ep]["task"])
            for key, value in cached[i].items():
                views[key][i].copy_(value)
        arrays["episode_index"][:] = [ep for ep, _ in located]
        arrays["frame_index"][:] = [t for _, t in located]
        if on_device:
            views.update(self._decode_on_device(located))
        else:
            # the bytes on this thread (shard file handles are not thread-safe), the decoding on the pool
            jobs = [
                (ep, v, t, self.data.frame_bytes(ep, v, t), arrays[image_key(v)][i])
                for i, (ep, t) in enumerate(located)
                for v in self.views
            ]
            if self.decode_threads > 1 and len(jobs) > 1:
                list(self._decode_pool().map(lambda job: self.data.decode_frame(*job), jobs))
            else:
                for job in jobs:
                    self.data.decode_frame(*job)
        out: dict[str, Any] = {}
        for key in (
            *(image_key(v) for v in self.views),
            STATE_KEY,
            ACTION_KEY,
            "action_is_pad",
        ):
            out[key] = views[key]
        out["task"] = tasks
        out["episode_index"], out["frame_index"] = views["episode_index"], views["frame_index"]
        out.update((key, views[key]) for key in cached[0])
        return out

    def _blocks(
        self, episode: int, cached: dict[str, torch.Tensor]
    ) -> dict[str, tuple[torch.dtype, tuple[int, ...]]]:
        """key -> (dtype, window shape) of every tensor of a batch, in the batch's order (`batch_blocks`)."""
        state, action = self.data.arrays(episode)
        blocks: dict[str, tuple[torch.dtype, tuple[int, ...]]] = {}
        for v in self.views if self.decode_device == "cpu" else ():  # device-decoded images are not in it
            spec = self.data.spec.view(v)
            blocks[image_key(v)] = (torch.uint8, (spec.height, spec.width, 3))
        blocks[STATE_KEY] = (_torch_dtype(state.dtype), tuple(state.shape[1:]))
        blocks[ACTION_KEY] = (_torch_dtype(action.dtype), (self.horizon, *action.shape[1:]))
        blocks["action_is_pad"] = (torch.bool, (self.horizon,))
        blocks["episode_index"] = blocks["frame_index"] = (torch.int64, ())
        for key, value in cached.items():
            blocks[key] = (value.dtype, tuple(value.shape))
        return blocks

    def batch_nbytes(self, n: int) -> int:
        """Bytes of the buffer of a batch of `n` windows (`batch`)."""
        episode, t = self.locate(0)
        return blocks_nbytes(self._blocks(episode, self._cached(episode, t)), n)

    def _decode_on_device(self, located: list[tuple[int, int]]) -> dict[str, torch.Tensor]:
        """observation.images.<view> -> uint8 [B, H, W, 3] on `decode_device`, every JPEG of the batch decoded
        in one torchvision.io.decode_jpeg call (nvJPEG on CUDA)."""
        from torchvision.io import decode_jpeg

        if get_worker_info() is not None:
            raise RuntimeError("decode_device='cuda' decodes in the main process: use num_workers=0")
        if self.data.encoding != "jpeg":
            raise ValueError(
                f"decode_device={self.decode_device!r} needs JPEG frames, the dataset has {self.data.encoding}"
            )
        keys = [(ep, v, t) for ep, t in located for v in self.views]
        data = [torch.frombuffer(bytearray(self.data.frame_bytes(*k)), dtype=torch.uint8) for k in keys]
        decoded = decode_jpeg(data, device=self.decode_device)  # list of [3, H, W]
        out = {}
        for j, v in enumerate(self.views):
            frames = decoded[j :: len(self.views)]  # this view's images, batch order
            spec = self.data.spec.view(v)
            for k, img in zip(keys[j :: len(self.views)], frames, strict=True):
                if tuple(img.shape) != (3, spec.height, spec.width):
                    raise FormatError(
                        f"{self.data.root}: episode {k[0]} images.{v} frame {k[2]}: decoded {tuple(img.shape)}, "
                        f"expected (3, {spec.height}, {spec.width})"
                    )
            out[image_key(v)] = torch.stack(frames).permute(0, 2, 3, 1)  # [B, H, W, 3]
        return out

    def _decode_pool(self) -> ThreadPoolExecutor:
        # one pool per process: a DataLoader worker forked from a parent that had one must not reuse its threads
        if self._pool is None or self._pool_pid != os.getpid():
            self._pool, self._pool_pid = ThreadPoolExecutor(self.decode_threads), os.getpid()
        return self._pool

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_pool"] = state["_pool_pid"] = None  # threads do not pickle (spawned DataLoader workers)
        return state

    def _window(self, index: int) -> dict[str, Any]:
        """The window at `index`, its images left as (episode, view, t) for `__getitems__` to decode."""
        ep_idx, t = self.locate(index)
        T = self.horizon
        state, action = self.data.arrays(ep_idx)  # [L, Ds], [L, Da]
        length = action.shape[0]
        steps = np.arange(t, t + T)  # [T]
        is_pad = steps >= length
        chunk = action[np.minimum(steps, length - 1)]  # [T, Da]
        ep = self.data.episodes[ep_idx]
        item: dict[str, Any] = {}
        for v in self.views:
            item[image_key(v)] = (ep_idx, v, t)
        item[STATE_KEY] = torch.from_numpy(state[t].copy())
        item[ACTION_KEY] = torch.from_numpy(chunk.copy())
        item["action_is_pad"] = torch.from_numpy(is_pad)
        item["task"] = ep["task"]
        item["episode_index"] = ep_idx
        item["frame_index"] = t
        item.update(self._cached(ep_idx, t))
        return item

    def _cached(self, ep_idx: int, t: int) -> dict[str, torch.Tensor]:
        """The caches' tensors of window (episode, t): keys wm.<name>, or wm.<role>.<name> by role."""
        out = {}
        for role, cache in self.caches.items():
            for key, value in cache.read_window(ep_idx, t, self.horizon).items():
                if role:
                    key = key.replace("wm.", f"wm.{role}.", 1)
                out[key] = (
                    value
                    if isinstance(value, torch.Tensor)
                    else torch.from_numpy(np.ascontiguousarray(value))
                )
        return out

    def _open_cache(self, cache: WindowCache | str) -> WindowCache:
        if isinstance(cache, str):  # a cache id under DIR/caches/ or a cache directory
            from pipeline.cache import TokenCache

            return TokenCache(self.data, cache)
        return cache


class WindowSampler(Sampler[int]):
    """Deterministic global shuffle from (seed, epoch); rank r takes positions r, r+W, r+2W, ... of it.

    Ranks get disjoint slices that together cover the epoch (with `drop_last`, the permutation is cut to a
    multiple of W so every rank yields the same count). `state_dict()` records (seed, epoch, position)
    where position counts the indices already *consumed* by training on this rank, which the trainer
    advances with `advance(n)` (DataLoader prefetching makes the iterator's own count run ahead).
    """

    def __init__(
        self,
        num_samples: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = False,
    ):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, {world_size})")
        self.num_samples, self.seed, self.rank, self.world_size = num_samples, seed, rank, world_size
        self.shuffle, self.drop_last = shuffle, drop_last
        self.epoch = 0
        self.position = 0
        self.offset = 0  # global positions of this epoch consumed before a change of world size

    def _order(self) -> np.ndarray:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            perm = torch.randperm(self.num_samples, generator=g).numpy()
        else:
            perm = np.arange(self.num_samples)
        perm = perm[self.offset :]
        if self.drop_last:
            perm = perm[: len(perm) - len(perm) % self.world_size]
        return perm[self.rank :: self.world_size]

    def __len__(self) -> int:
        return len(self._order()) - self.position

    def __iter__(self):
        order = self._order()
        for i in order[self.position :]:
            yield int(i)

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.position, self.offset = epoch, 0, 0

    def advance(self, n: int) -> None:
        self.position += n

    def state_dict(self) -> dict[str, int]:
        return {
            "seed": self.seed,
            "epoch": self.epoch,
            "position": self.position,
            "offset": self.offset,
            "num_samples": self.num_samples,
            "world_size": self.world_size,
        }

    def load_state_dict(self, state: dict[str, int]) -> None:
        if state["num_samples"] != self.num_samples:
            raise ValueError(
                f"sampler state is for {state['num_samples']} samples, dataset has {self.num_samples}"
            )
        self.seed, self.epoch = state["seed"], state["epoch"]
        if state["world_size"] == self.world_size:
            self.offset, self.position = state["offset"], state["position"]
        else:
            # Another world size: every rank had consumed `position` indices, i.e. the first
            # position * old_world entries of the epoch's permutation; split the rest anew.
            self.offset, self.position = state["offset"] + state["position"] * state["world_size"], 0


def _torch_dtype(dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.zeros(0, dtype=dtype)).dtype


ALIGN = 64  # bytes; every key's block in the batch buffer starts on this boundary


def _block_offsets(
    blocks: dict[str, tuple[torch.dtype, tuple[int, ...]]], batch: int
) -> tuple[dict[str, int], int]:
    """key -> byte offset of its block in the batch buffer, and the buffer's size."""
    layout, total = {}, 0
    for key, (dtype, shape) in blocks.items():
        layout[key] = total
        total += -(-batch * math.prod(shape) * dtype.itemsize // ALIGN) * ALIGN
    return layout, total


def blocks_nbytes(blocks: dict[str, tuple[torch.dtype, tuple[int, ...]]], batch: int) -> int:
    """Bytes of the buffer `batch_blocks(blocks, batch)` lays out."""
    return _block_offsets(blocks, batch)[1]


def batch_blocks(
    blocks: dict[str, tuple[torch.dtype, tuple[int, ...]]], batch: int, buffer: torch.Tensor | None = None
) -> dict[str, torch.Tensor]:
    """key -> (dtype, item shape) -> key -> [batch, *shape] tensor, every one a typed view of ONE byte buffer
    (`buffer` when given, else a new one, in shared memory inside a DataLoader worker), each block aligned to
    ALIGN bytes."""
    layout, total = _block_offsets(blocks, batch)
    if buffer is None:
        buffer = torch.empty(total, dtype=torch.uint8)  # [bytes] one storage for the whole batch
        if get_worker_info() is not None:
            buffer.share_memory_()
    elif buffer.dtype != torch.uint8 or buffer.numel() < total or buffer.data_ptr() % ALIGN:
        raise ValueError(f"batch buffer: need uint8, >= {total} bytes, {ALIGN}-byte aligned")
    out = {}
    for key, (dtype, shape) in blocks.items():
        nbytes = batch * math.prod(shape) * dtype.itemsize
        out[key] = buffer[layout[key] : layout[key] + nbytes].view(dtype).view(batch, *shape)  # [B, ...]
    return out


def _item_blocks(item: dict[str, Any]) -> dict[str, tuple[torch.dtype, tuple[int, ...]]]:
    """key -> (dtype, item shape) of its block in `collate_windows`'s buffer; ints become an int64 [B] block,
    other values (strings) stay lists."""
    blocks: dict[str, tuple[torch.dtype, tuple[int, ...]]] = {}
    for key, value in item.items():
        if isinstance(value, torch.Tensor):
            blocks[key] = (value.dtype, tuple(value.shape))
        elif isinstance(value, int | np.integer) and not isinstance(value, bool):
            blocks[key] = (torch.int64, ())
    return blocks


def collate_windows(items: list[dict[str, Any]], buffer: torch.Tensor | None = None) -> dict[str, Any]:
    """Batch windows like `default_collate` (same keys, shapes [B, ...] and dtypes; ints as int64 tensors,
    strings as lists), but with every tensor a contiguous typed view of ONE byte buffer (`buffer` when given,
    see `batch_blocks`).

    A DataLoader worker hands a batch to the main process through one shared-memory segment per storage;
    with the default collate that is one per key (7+ per window batch), which costs more than decoding the
    images. Here it is one per batch (none through a `WindowLoader`'s BatchRing). (`WindowDataset.batch` builds
    the same batch without the items.)
    """
    if not items:
        raise ValueError("collate_windows needs at least one item")
    first = items[0]
    blocks = _item_blocks(first)
    views = batch_blocks(blocks, len(items), buffer)
    out: dict[str, Any] = {}
    for key in first:
        values = [it[key] for it in items]
        if key not in blocks:
            out[key] = values
        elif blocks[key] == (torch.int64, ()) and not isinstance(values[0], torch.Tensor):
            out[key] = views[key].copy_(torch.tensor([int(v) for v in values], dtype=torch.int64))
        else:
            out[key] = torch.stack(values, out=views[key])
    return out


class BatchRing:
    """Shared-memory slots through which a DataLoader's workers hand whole batches to the main process.

    torch's own hand-off gives every batch a new shared-memory segment: the worker creates and maps it, passes
    its file descriptor over a socket, the main process maps it and later unmaps it. That costs ~0.9 ms per
    batch of the main process on this project's 2-core machine (more than decoding the batch's 16 JPEGs), and
    at 2 workers the main process's share of the cores is what the workers lose. Here each worker owns `slots`
    slots of one segment created once per iterator: it builds a batch in its next free slot
    (`WindowDataset.batch(buffer=...)`) and sends only the slot's number and the batch's layout; the main
    process copies the batch out as it receives it (one memcpy; the batch it gets owns its memory, as with
    torch's hand-off) and frees the slot. One counting semaphore per worker holds its free slots; the worker
    frees a slot in the order it filled them, because the main process receives a worker's batches in order.
    """

    def __init__(self, workers: int, slots: int, slot_bytes: int, context: Any):
        if workers < 1 or slots < 1 or slot_bytes < 1:
            raise ValueError(
                f"BatchRing needs workers, slots, slot_bytes >= 1, got {workers}, {slots}, {slot_bytes}"
            )
        self.key = uuid.uuid4().hex
        self.owner = os.getpid()  # the main process (the workers' parent)
        self.slots = slots
        self.slot_bytes = -(-slot_bytes // ALIGN) * ALIGN
        self.memory = torch.empty(
            workers * slots * self.slot_bytes + ALIGN, dtype=torch.uint8
        ).share_memory_()
        self._base = -self.memory.data_ptr() % ALIGN  # first ALIGN-aligned byte of the segment
        self.free = [context.Semaphore(slots) for _ in range(workers)]
        self._next = [0] * workers  # the slot a worker fills next (each worker advances its own copy)

    def slot(self, worker: int, slot: int) -> torch.Tensor:
        start = self._base + (worker * self.slots + slot) * self.slot_bytes
        return self.memory[start : start + self.slot_bytes]

    def put(self, worker: int, build: Any) -> Any:
        """In a worker: `build(buffer)` -> the batch, built in this worker's next free slot; returns what the
        worker hands over (a `_SlotBatch`, which unpickles in the main process as the batch)."""
        while not self.free[worker].acquire(timeout=1.0):  # every slot still waits for the main process
            if os.getppid() != self.owner:
                raise RuntimeError("DataLoader worker: the main process is gone")
        slot = self._next[worker]
        self._next[worker] = (slot + 1) % self.slots
        try:
            buffer = self.slot(worker, slot)
            return _SlotBatch(self.key, worker, slot, buffer, build(buffer))
        except BaseException:
            self.free[worker].release()
            raise

    def receive(self, worker: int, slot: int, nbytes: int) -> torch.Tensor:
        """In the main process: the first `nbytes` of a slot, copied out; the slot is free again."""
        out = torch.empty(nbytes, dtype=torch.uint8)
        # numpy's copy is one memcpy on this thread; torch's copy_ would split it over the intra-op threads,
        # which the trainer's main process keeps for the model
        np.copyto(out.numpy(), self.slot(worker, slot)[:nbytes].numpy())
        self.free[worker].release()
        return out


_RINGS: dict[str, BatchRing] = {}  # key -> ring of a live WindowLoader iterator (main process)


class _SlotBatch:
    """A batch built in a BatchRing slot; pickles as (ring, slot, layout), unpickles as the batch itself."""

    def __init__(self, key: str, worker: int, slot: int, buffer: torch.Tensor, batch: dict[str, Any]):
        self.key, self.worker, self.slot, self.batch = key, worker, slot, batch
        self.layout: dict[
            str, Any
        ] = {}  # key -> ("tensor", byte offset in the slot, dtype, shape) | ("value", v)
        self.nbytes = 0  # bytes of the slot the batch uses
        base = buffer.data_ptr()
        for name, value in batch.items():
            if not isinstance(value, torch.Tensor):
                self.layout[name] = ("value", value)
                continue
            offset, size = value.data_ptr() - base, value.numel() * value.element_size()
            if offset < 0 or offset + size > buffer.numel():  # the layout sent is offsets into the slot
                raise RuntimeError(f"BatchRing: batch tensor {name!r} is not in its slot")
            self.layout[name] = ("tensor", offset, value.dtype, tuple(value.shape))
            self.nbytes = max(self.nbytes, offset + size)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return _receive_batch, (self.key, self.worker, self.slot, self.nbytes, self.layout)


def _receive_batch(key: str, worker: int, slot: int, nbytes: int, layout: dict[str, Any]) -> dict[str, Any]:
    ring = _RINGS.get(key)
    if ring is None:
        raise RuntimeError(f"a batch of DataLoader ring {key} arrived after its iterator was closed")
    buffer = ring.receive(worker, slot, nbytes)
    out: dict[str, Any] = {}
    for name, entry in layout.items():
        if entry[0] == "value":
            out[name] = entry[1]
        else:
            _, offset, dtype, shape = entry
            size = math.prod(shape) * dtype.itemsize
            out[name] = buffer[offset : offset + size].view(dtype).view(shape)
    return out


class _RingBuilder:
    """What builds batches in a WindowLoader's BatchRing (the loader sets `ring` for the workers it starts)."""

    def __init__(self) -> None:
        self.ring: BatchRing | None = None
        self.ring_batch = 0  # windows a ring slot holds

    def _built(self, n: int, build: Any) -> Any:
        """`build(buffer)` -> a batch of `n` windows: in this worker's next ring slot inside a ring's worker, else
        `build(None)` (the main process, no ring, or larger than a slot: torch's own hand-off)."""
        info = get_worker_info()
        if self.ring is None or info is None or n > self.ring_batch:
            return build(None)
        return self.ring.put(info.id, build)


class BatchedWindows(Dataset, _RingBuilder):
    """`WindowDataset` indexed by a whole batch of window indices: `ds[indices]` = `windows.batch(indices)`.
    Use with `DataLoader(BatchedWindows(w), sampler=BatchSampler(sampler, B, drop_last), batch_size=None,
    collate_fn=identity)`: the worker builds the collated batch in one pass, no per-window items. Inside the
    workers of a `WindowLoader`, batches go through its `BatchRing`."""

    def __init__(self, windows: WindowDataset):
        _RingBuilder.__init__(self)
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, indices: list[int]) -> Any:
        return self._built(len(indices), lambda buffer: self.windows.batch(indices, buffer))


def identity(batch: Any) -> Any:
    """collate_fn of a DataLoader over `BatchedWindows` (the batch is already collated; picklable for spawn)."""
    return batch


class RingCollate(_RingBuilder):
    """collate_fn of a `WindowLoader` over per-window items (a mixture of datasets): `collate_windows`, built in
    the worker's BatchRing slot when the loader has workers."""

    def __call__(self, items: list[dict[str, Any]]) -> Any:
        return self._built(len(items), lambda buffer: collate_windows(items, buffer))


class WindowLoader(DataLoader):
    """The DataLoader of `window_loader` and `mixture_loader`: with workers, each iterator hands batches over a
    `BatchRing` of `prefetch_factor` slots per worker (the batches torch lets a worker have in flight), sized
    for a full batch; the ring lives as long as the iterator. `_get_iterator` is private DataLoader API: the
    torch sources it relies on are pinned by tests/test_loader_ring_contract.py (docs/design_notes.md)."""

    def _ring_user(self) -> tuple[_RingBuilder, int, int] | None:
        """What builds batches in the ring, windows per batch, bytes per batch (None: no ring)."""
        if isinstance(self.dataset, BatchedWindows):
            batch = int(getattr(self.sampler, "batch_size", 1))
            return self.dataset, batch, self.dataset.windows.batch_nbytes(batch)
        if isinstance(self.collate_fn, RingCollate) and self.batch_size:
            parts: list[Any] = (
                list(self.dataset.datasets) if isinstance(self.dataset, ConcatDataset) else [self.dataset]
            )
            nbytes = max(blocks_nbytes(_item_blocks(d[0]), self.batch_size) for d in parts if len(d))
            return self.collate_fn, self.batch_size, nbytes
        return None

    def _get_iterator(self) -> Any:
        user = self._ring_user() if self.num_workers > 0 else None
        if user is None:
            return super()._get_iterator()
        builder, batch, nbytes = user
        context = self.multiprocessing_context or torch.multiprocessing
        ring = BatchRing(self.num_workers, self.prefetch_factor or 2, nbytes, context)
        _RINGS[ring.key] = ring
        builder.ring, builder.ring_batch = ring, batch  # the workers get it as they start
        try:
            iterator = super()._get_iterator()
        except BaseException:
            _RINGS.pop(ring.key, None)
            raise
        finally:
            builder.ring = None
        weakref.finalize(iterator, _RINGS.pop, ring.key, None)
        return iterator


def window_loader(
    windows: WindowDataset,
    sampler: Sampler[int] | Iterable[int],
    batch_size: int,
    drop_last: bool = True,
    **kwargs: Any,
) -> DataLoader:
    """A DataLoader of collated window batches in `sampler`'s order: each worker (or the main process) builds
    a whole batch with `WindowDataset.batch` (workers hand it over through a `BatchRing`). `kwargs` go to
    DataLoader (num_workers, prefetch_factor, generator, ...); the batches equal `DataLoader(windows,
    batch_size, sampler=sampler, collate_fn=collate_windows)`'s."""
    return WindowLoader(
        BatchedWindows(windows),
        sampler=BatchSampler(sampler, batch_size, drop_last),
        batch_size=None,
        collate_fn=identity,
        **kwargs,
    )


def mixture_loader(
    dataset: Dataset,
    sampler: Sampler[int] | Iterable[int],
    batch_size: int,
    drop_last: bool = True,
    **kwargs: Any,
) -> DataLoader:
    """A DataLoader of `collate_windows` batches of per-window items (e.g. a ConcatDataset of WindowDatasets,
    the trainer's mixture of datasets) in `sampler`'s order; with workers, batches come through a `BatchRing`.
    The batches equal `DataLoader(dataset, batch_size, sampler=sampler, collate_fn=collate_windows)`'s."""
    return WindowLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        drop_last=drop_last,
        collate_fn=RingCollate(),
        **kwargs,
    )
