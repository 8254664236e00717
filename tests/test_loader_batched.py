"""WindowDataset.__getitems__ (what torch's DataLoader calls per batch): the same windows as __getitem__, with the
batch's images decoded in one pass (on threads when asked), also inside DataLoader workers; WindowDataset.batch /
window_loader (the trainer's path): the collated batch built in one pass equals torch's default_collate of the
windows."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import DataLoader


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    from libero_fixtures import ingested_two_demos

    return ingested_two_demos(tmp_path_factory.mktemp("batched"), size=24)


def _equal(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == b[key].dtype and torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


@pytest.mark.parametrize("threads", [1, 3])
def test_getitems_equals_getitem(dataset_dir, threads):
    from pipeline.loader import WindowDataset

    ds = WindowDataset(str(dataset_dir), horizon=4, decode_threads=threads)
    indices = [15, 0, 8, 3, 3, 12]
    batch = ds.__getitems__(indices)
    assert len(batch) == len(indices)
    for index, item in zip(indices, batch, strict=True):
        _equal(item, ds[index])
        assert item["observation.images.agentview"].is_contiguous()


def test_dataloader_batches_equal_per_item_windows_with_worker_threads(dataset_dir):
    from pipeline.loader import WindowDataset, collate_windows

    ds = WindowDataset(str(dataset_dir), horizon=4, decode_threads=2)
    order = [5, 1, 14, 2, 9, 0, 11, 7]
    loader = DataLoader(ds, batch_size=4, sampler=order, num_workers=2, collate_fn=collate_windows)
    got = list(loader)
    plain = WindowDataset(str(dataset_dir), horizon=4)
    for b, batch in enumerate(got):
        expected = collate_windows([plain[i] for i in order[4 * b : 4 * b + 4]])
        _equal(batch, expected)


def test_decode_threads_must_be_positive(dataset_dir):
    from pipeline.loader import WindowDataset

    with pytest.raises(ValueError, match="decode_threads"):
        WindowDataset(str(dataset_dir), decode_threads=0)


def test_threaded_decoding_of_many_batches_is_exact(dataset_dir):
    """Shard file handles are not thread-safe: only the decoding may run on the pool (a race shows as a corrupt
    JPEG or a wrong image within a few batches)."""
    import numpy as np

    from pipeline.loader import WindowDataset

    threaded = WindowDataset(str(dataset_dir), horizon=2, decode_threads=4)
    plain = WindowDataset(str(dataset_dir), horizon=2)
    rng = np.random.default_rng(0)
    for _ in range(40):
        indices = rng.integers(0, len(plain), 16).tolist()
        for index, item in zip(indices, threaded.__getitems__(indices), strict=True):
            _equal(item, plain[index])


class _Cache:
    """A stand-in token cache (WindowCache): bf16 tokens that encode (episode, frame), as a cache would."""

    def read_window(self, episode_index, frame_index, horizon):
        base = torch.arange(horizon + 1, dtype=torch.float32)[:, None, None] + frame_index  # [T+1, 1, 1]
        patch = (base + 100 * episode_index).expand(horizon + 1, 3, 2).to(torch.bfloat16)  # [T+1, P=3, D=2]
        return {
            "wm.patch_tokens": patch.contiguous(),
            "wm.is_pad": torch.arange(horizon + 1) + frame_index >= 9,
        }


@pytest.mark.parametrize("threads", [1, 3])
def test_batch_equals_default_collate_of_the_windows(dataset_dir, threads):
    from torch.utils.data import default_collate

    from pipeline.loader import WindowDataset

    ds = WindowDataset(str(dataset_dir), horizon=4, cache=_Cache(), decode_threads=threads)
    indices = [15, 0, 8, 3, 3, 12, 6]  # both episodes, a window past an episode's end (padding), a repeat
    got = ds.batch(indices)
    ref = default_collate([ds[i] for i in indices])
    assert list(got) == list(ref)  # same keys in the same order
    for key, value in ref.items():
        if isinstance(value, torch.Tensor):
            assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
            assert torch.equal(got[key], value), key
            assert got[key].is_contiguous()
        else:
            assert got[key] == value, key
    assert got["action_is_pad"].any()  # the padded window is in the batch
    storages = {v.untyped_storage().data_ptr() for v in got.values() if isinstance(v, torch.Tensor)}
    assert len(storages) == 1  # one buffer: one shared-memory segment per batch from a worker
    with pytest.raises(IndexError, match="out of range"):
        ds.batch([0, len(ds)])


def test_window_loader_with_workers_equals_the_plain_dataloader(dataset_dir):
    from torch.utils.data import default_collate

    from pipeline.loader import WindowDataset, window_loader

    ds = WindowDataset(str(dataset_dir), horizon=4, cache=_Cache())
    order = [5, 1, 14, 2, 9, 0, 11, 7, 13, 4]
    for workers, drop_last in ((0, False), (2, True)):
        got = list(window_loader(ds, order, 4, drop_last=drop_last, num_workers=workers))
        assert [len(b["task"]) for b in got] == ([4, 4, 2] if not drop_last else [4, 4])
        for b, batch in enumerate(got):
            _equal(batch, default_collate([ds[i] for i in order[4 * b : 4 * b + 4]]))


def test_device_decoding_is_refused_without_cuda_and_equals_cpu_with_it(dataset_dir):
    from pipeline.loader import WindowDataset

    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device is available"):
            WindowDataset(str(dataset_dir), horizon=4, decode_device="cuda")
        with pytest.raises(ValueError, match="'cpu' or a CUDA device"):
            WindowDataset(str(dataset_dir), horizon=4, decode_device="meta")
        pytest.skip("no CUDA device: the nvJPEG path itself runs on GPU machines only")
    gpu = WindowDataset(str(dataset_dir), horizon=4, decode_device="cuda")
    cpu = WindowDataset(str(dataset_dir), horizon=4)
    indices = [15, 0, 8, 3]
    got, ref = gpu.batch(indices), cpu.batch(indices)
    assert list(got) == list(ref)
    for key, value in ref.items():
        if key.startswith("observation.images."):
            assert got[key].device.type == "cuda" and got[key].dtype == torch.uint8
            diff = (got[key].cpu().int() - value.int()).abs()
            assert diff.float().mean() < 1.0 and diff.max() <= 16, key  # nvJPEG's IDCT/upsampling differ
        elif isinstance(value, torch.Tensor):
            assert torch.equal(got[key], value), key


@pytest.mark.parametrize("context", [None, "spawn"])
def test_window_loader_workers_hand_batches_over_the_ring_and_each_batch_owns_its_memory(
    dataset_dir, context
):
    """With workers, window_loader's batches come through a BatchRing (one slot per batch in flight, refilled
    by the worker as soon as the main process copied it out): many batches through a 1-slot ring, all held at
    once, still equal the windows (a batch that aliased its slot would show a later batch's images); two epochs
    of persistent workers; the ring is gone with its iterator."""
    import gc

    from torch.utils.data import default_collate

    from pipeline import loader as loader_mod
    from pipeline.loader import WindowDataset, window_loader

    ds = WindowDataset(str(dataset_dir), horizon=4, cache=_Cache())
    order = [(7 * i + 3) % len(ds) for i in range(36)]
    kw = {"multiprocessing_context": context, "persistent_workers": True} if context else {}
    loader = window_loader(ds, order, 3, num_workers=2, prefetch_factor=1, **kw)
    for _epoch in range(2 if context else 1):
        got = list(loader)
        assert len(got) == 12
        for b, batch in enumerate(got):
            _equal(batch, default_collate([ds[i] for i in order[3 * b : 3 * b + 3]]))
            # torch's own hand-off would give a shared-memory storage; the ring's batch is a private copy
            assert not batch["observation.images.agentview"].untyped_storage().is_shared()
            storages = {v.untyped_storage().data_ptr() for v in batch.values() if isinstance(v, torch.Tensor)}
            assert len(storages) == 1
    del loader, got
    gc.collect()
    assert loader_mod._RINGS == {}


def test_ring_batches_larger_than_its_slots_and_worker_errors(dataset_dir):
    """A WindowLoader whose sampler yields index lists of any size (its slots are sized for one window): the
    larger batches take torch's own hand-off, every batch still equals the windows; a bad index in a worker
    raises in the main process."""
    from torch.utils.data import default_collate

    from pipeline.loader import BatchedWindows, WindowDataset, WindowLoader, identity

    ds = WindowDataset(str(dataset_dir), horizon=4)
    lists = [[3, 1, 4], [1], [5, 9, 2, 6], [5], [3]]
    loader = WindowLoader(
        BatchedWindows(ds), sampler=lists, batch_size=None, collate_fn=identity, num_workers=2
    )
    got = list(loader)
    for batch, indices in zip(got, lists, strict=True):
        _equal(batch, default_collate([ds[i] for i in indices]))
    assert [got[i]["observation.images.agentview"].untyped_storage().is_shared() for i in range(5)] == [
        True,
        False,
        True,
        False,
        False,
    ]
    bad = WindowLoader(
        BatchedWindows(ds), sampler=[[0], [len(ds)]], batch_size=None, collate_fn=identity, num_workers=1
    )
    with pytest.raises(IndexError, match="out of range"):
        list(bad)


def test_ring_refuses_a_batch_outside_its_slot_and_frees_the_slot():
    """The layout a worker sends is offsets into its slot: a batch tensor elsewhere is an error, and the slot
    is free again afterwards (with one slot, a leaked one would make the next put wait)."""
    import multiprocessing

    from pipeline.loader import BatchRing

    ring = BatchRing(1, 1, 256, multiprocessing.get_context("fork"))
    with pytest.raises(RuntimeError, match="'x' is not in its slot"):
        ring.put(0, lambda buffer: {"x": torch.zeros(4)})
    got = ring.put(0, lambda buffer: {"x": buffer[:8].view(torch.int64), "task": ["t"]})
    assert got.slot == 0 and got.batch["task"] == ["t"]


def test_mixture_loader_workers_hand_collated_items_over_the_ring(dataset_dir):
    """A mixture of datasets (ConcatDataset, per-window items): with 2 workers and one ring slot each, every
    batch, all held at once, equals collate_windows of its windows and is a private copy (not torch's
    shared-memory hand-off)."""
    from torch.utils.data import ConcatDataset

    from pipeline.loader import WindowDataset, collate_windows, mixture_loader

    parts = [
        WindowDataset(str(dataset_dir), horizon=4, cache=_Cache()),
        WindowDataset(str(dataset_dir), horizon=4, cache=_Cache(), episodes=[1]),
    ]
    mix = ConcatDataset(parts)
    order = [(5 * i + 2) % len(mix) for i in range(30)]
    got = list(mixture_loader(mix, order, 3, num_workers=2, prefetch_factor=1))
    assert len(got) == 10
    for b, batch in enumerate(got):
        _equal(batch, collate_windows([mix[i] for i in order[3 * b : 3 * b + 3]]))
        assert not batch["observation.images.agentview"].untyped_storage().is_shared()


def test_ring_refuses_a_batch_tensor_that_runs_past_its_slot():
    """A tensor that starts in the slot but ends in the next one would be sent cut short: refused."""
    import multiprocessing

    from pipeline.loader import BatchRing

    ring = BatchRing(1, 2, 256, multiprocessing.get_context("fork"))
    start = ring.slot(0, 0).data_ptr() - ring.memory.data_ptr()
    with pytest.raises(RuntimeError, match="'x' is not in its slot"):
        ring.put(0, lambda buffer: {"x": ring.memory[start + 250 : start + 262]})
