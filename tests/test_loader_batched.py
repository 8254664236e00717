"""WindowDataset.__getitems__ (what torch's DataLoader calls per batch): the same windows as __getitem__, with the
batch's images decoded in one pass (on threads when asked), also inside DataLoader workers."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import DataLoader


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    from libero_fixtures import write_libero_file

    from pipeline.cli import main

    root = tmp_path_factory.mktemp("batched")
    write_libero_file(root / "src" / "a_demo.hdf5", num_demos=2, lengths=[9, 7], size=24)
    assert main(["ingest", "libero", str(root / "src"), "--out", str(root / "ds"), "--no-progress"]) == 0
    return root / "ds"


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
