"""WindowSampler: deterministic (seed, epoch) shuffle, disjoint rank slices, exact resume, resharding."""

import numpy as np
import torch
from libero_fixtures import write_libero_file
from torch.utils.data import DataLoader

from pipeline.cli import main
from pipeline.loader import WindowDataset, WindowSampler


def test_ranks_are_disjoint_and_cover_the_epoch():
    n = 103
    for world in (2, 3):
        slices = [list(WindowSampler(n, seed=5, rank=r, world_size=world)) for r in range(world)]
        flat = [i for s in slices for i in s]
        assert sorted(flat) == list(range(n))  # disjoint and covering
        even = [
            list(WindowSampler(n, seed=5, rank=r, world_size=world, drop_last=True)) for r in range(world)
        ]
        assert len({len(s) for s in even}) == 1 and len(set(sum(even, []))) == len(sum(even, []))


def test_order_depends_on_seed_and_epoch_only():
    a = WindowSampler(50, seed=1)
    b = WindowSampler(50, seed=1)
    assert list(a) == list(b)
    a.set_epoch(1)
    assert list(a) != list(b) and sorted(a) == sorted(b)
    assert list(WindowSampler(50, seed=2)) != list(b)
    expected = torch.randperm(50, generator=torch.Generator().manual_seed(1 * 1_000_003 + 0)).tolist()
    assert list(b) == expected


def test_resume_continues_the_exact_order():
    full = WindowSampler(40, seed=3, rank=1, world_size=2)
    order = list(full)
    s = WindowSampler(40, seed=3, rank=1, world_size=2)
    s.advance(7)
    state = s.state_dict()
    resumed = WindowSampler(40, seed=0, rank=1, world_size=2)
    resumed.load_state_dict(state)
    assert list(resumed) == order[7:]


def test_resume_after_an_epoch_boundary_continues_that_epochs_order():
    """Saved inside epoch 1 (as the trainer does: set_epoch at the boundary, then advance): the resumed
    sampler yields the rest of epoch 1's permutation and then epoch 2's, as the uninterrupted run does."""
    n, seed = 30, 4
    full = WindowSampler(n, seed=seed)
    epochs = []
    for epoch in range(3):
        full.set_epoch(epoch)
        epochs.append(list(full))
    assert epochs[0] != epochs[1] != epochs[2]
    s = WindowSampler(n, seed=seed)
    s.advance(n)  # epoch 0 consumed
    s.set_epoch(s.epoch + 1)
    s.advance(11)
    resumed = WindowSampler(n, seed=seed)  # a fresh process: epoch 0 until the state says otherwise
    resumed.load_state_dict(s.state_dict())
    assert resumed.epoch == 1 and list(resumed) == epochs[1][11:]
    resumed.set_epoch(resumed.epoch + 1)
    assert list(resumed) == epochs[2]


def test_reshard_to_another_world_size_covers_the_rest_once():
    n = 60
    old = [WindowSampler(n, seed=9, rank=r, world_size=2) for r in range(2)]
    consumed = []
    for s in old:
        consumed += list(s)[:10]
        s.advance(10)
    new = []
    for r in range(3):
        s = WindowSampler(n, seed=9, rank=r, world_size=3)
        s.load_state_dict(old[0].state_dict())
        new += list(s)
    assert sorted(consumed + new) == list(range(n))


def test_dataloader_with_workers_matches_direct_reads(tmp_path):
    write_libero_file(tmp_path / "src" / "a_demo.hdf5", num_demos=3, lengths=[9, 5, 7])
    assert (
        main(["ingest", "libero", str(tmp_path / "src"), "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    )
    ds = WindowDataset(str(tmp_path / "ds"), horizon=4)
    sampler = WindowSampler(len(ds), seed=0)
    loader = DataLoader(ds, batch_size=4, sampler=sampler, num_workers=2)
    order = list(sampler)
    seen = []
    for batch in loader:
        assert batch["observation.images.agentview"].shape[1:] == (32, 32, 3)
        assert batch["action"].shape[1:] == (4, 7)
        for j, (e, t) in enumerate(
            zip(batch["episode_index"].tolist(), batch["frame_index"].tolist(), strict=True)
        ):
            direct = ds[order[len(seen)]]
            assert (e, t) == (direct["episode_index"], direct["frame_index"])
            np.testing.assert_array_equal(batch["action"][j].numpy(), direct["action"].numpy())
            seen.append((e, t))
    assert len(seen) == len(ds) == 21


def test_collate_windows_equals_default_collate_with_shared_storages(tmp_path):
    from torch.utils.data import default_collate

    from pipeline.loader import collate_windows

    write_libero_file(tmp_path / "src" / "a_demo.hdf5", num_demos=2, lengths=[9, 5])
    assert (
        main(["ingest", "libero", str(tmp_path / "src"), "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    )
    ds = WindowDataset(str(tmp_path / "ds"), horizon=4)
    items = [ds[i] for i in (0, 3, 8, 12)]
    ours, ref = collate_windows(items), default_collate(items)
    assert list(ours) == list(ref)
    for key, value in ref.items():
        if isinstance(value, torch.Tensor):
            assert (
                ours[key].dtype == value.dtype
                and ours[key].shape == value.shape
                and ours[key].is_contiguous()
            )
            assert torch.equal(ours[key], value), key
        else:
            assert ours[key] == value
    storage = ours["observation.images.agentview"].untyped_storage().data_ptr()
    assert ours["observation.images.eye_in_hand"].untyped_storage().data_ptr() == storage
    assert (
        ours["observation.state"].untyped_storage().data_ptr() == ours["action"].untyped_storage().data_ptr()
    )
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate_windows)
    batches = list(loader)
    assert sum(len(b["task"]) for b in batches) == len(ds)
    assert torch.equal(batches[0]["action"], default_collate([ds[i] for i in range(4)])["action"])
