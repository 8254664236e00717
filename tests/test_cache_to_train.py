"""The cache stage meets the trainer: a real `pipeline cache-vggt` cache (reduced official VGGT-Omega model)
attached through `--data.caches` turns the world-model loss on, and a cache of another dataset is refused."""

import shutil

import pytest
from conftest import cache_vggt, ingest_libero

from pipeline.cache import open_cache
from pipeline.schema import FormatError
from train.cli import main as train_main
from train.metrics import read_metrics


@pytest.fixture(scope="module")
def cached_dataset(tmp_path_factory):
    ds = ingest_libero(tmp_path_factory.mktemp("cache_to_train") / "ds", [6, 5])
    return ds, cache_vggt(ds, "--dtype", "int8")


def test_trainer_uses_a_real_cache(cached_dataset, tmp_path, capsys):
    ds, cache_dir = cached_dataset
    cache = open_cache(str(cache_dir))
    assert cache.layer == 3 and list(cache.episode_lengths) == [6, 5]
    argv = [
        "--config",
        "debug",
        f"--data.roots={ds}",
        f"--data.caches={cache_dir}",
        f"--out_dir={tmp_path / 'run'}",
        "--steps=2",
        "--log.progress=false",
        "--log.tensorboard=false",
        "--data.batch_size=2",
        "--model.vggt_layer=3",
        "--model.world_model.token_dim=128",
        "--model.world_model.num_patches=16",
    ]
    assert train_main(argv, default_recipe="debug") == 0
    assert "world-model loss OFF" not in capsys.readouterr().out
    recs = [m for m in read_metrics(tmp_path / "run") if "loss" in m]
    assert [r["step"] for r in recs] == [1, 2] and all(r["loss_wm"] > 0 for r in recs)


def test_cache_of_another_dataset_is_refused(cached_dataset, tmp_path):
    ds, cache_dir = cached_dataset
    other = ingest_libero(tmp_path / "other", [6, 5], seed=9, name="b_demo")
    shutil.copytree(cache_dir, other / "caches" / cache_dir.name)
    with pytest.raises(FormatError, match="another dataset"):
        open_cache(str(other / "caches" / cache_dir.name))


def test_trainer_refuses_a_cache_of_another_root(cached_dataset, tmp_path):
    ds, cache_dir = cached_dataset
    other = ingest_libero(tmp_path / "other", [6, 5], seed=3, name="c_demo")
    argv = [
        "--config",
        "debug",
        f"--data.roots={other}",
        f"--data.caches={cache_dir}",
        f"--out_dir={tmp_path / 'r'}",
        "--steps=1",
        "--log.progress=false",
        "--log.tensorboard=false",
        "--model.vggt_layer=3",
        "--model.world_model.token_dim=128",
        "--model.world_model.num_patches=16",
    ]
    assert train_main(argv, default_recipe="debug") != 0


TRAIN = [
    "--config",
    "debug",
    "--steps=2",
    "--log.progress=false",
    "--log.tensorboard=false",
    "--data.batch_size=2",
    "--model.vggt_layer=3",
    "--model.world_model.token_dim=128",
    "--model.world_model.num_patches=16",
]


def extra_cache(ds, *options):
    """Another cache of the fixture dataset (the parity weights); returns its directory."""
    before = set((ds / "caches").iterdir())
    cache_vggt(ds, "--dtype", "int8", *options)
    (new,) = set((ds / "caches").iterdir()) - before
    return new


def test_mixed_target_view_trains_through_train_with_a_cache_per_role(cached_dataset, tmp_path, capsys):
    """80 % wrist / 20 % third person (the paper's ablation): data.caches = wrist, data.third_person_caches."""
    ds, wrist = cached_dataset
    third = next((p for p in (ds / "caches").iterdir() if "-agentview-" in p.name), None) or extra_cache(
        ds, "--target-view", "third_person"
    )
    assert open_cache(str(third)).descriptor["target_view"] == "agentview"
    argv = [
        *TRAIN,
        f"--data.roots={ds}",
        f"--data.caches={wrist}",
        f"--data.third_person_caches={third}",
        "--model.target_view=mixed",
        f"--out_dir={tmp_path / 'mixed'}",
    ]
    assert train_main(argv, default_recipe="debug") == 0
    recs = [m for m in read_metrics(tmp_path / "mixed") if "loss" in m]
    assert [r["step"] for r in recs] == [1, 2] and all(r["loss_wm"] > 0 for r in recs)
    capsys.readouterr()
    # mixed with a single cache per root: refused before any step, naming both options
    argv = [
        *TRAIN,
        f"--data.roots={ds}",
        f"--data.caches={wrist}",
        "--model.target_view=mixed",
        f"--out_dir={tmp_path / 'one'}",
    ]
    assert train_main(argv, default_recipe="debug") != 0
    assert "data.third_person_caches" in capsys.readouterr().err
    assert not (tmp_path / "one" / "checkpoints").exists()


def test_a_cache_of_another_view_role_is_refused(cached_dataset, tmp_path, capsys):
    ds, wrist = cached_dataset  # the fixture cache is of the wrist view (eye_in_hand)
    assert open_cache(str(wrist)).descriptor["target_view"] == "eye_in_hand"
    argv = [
        *TRAIN,
        f"--data.roots={ds}",
        f"--data.caches={wrist}",
        "--model.target_view=third_person",
        f"--out_dir={tmp_path / 'r'}",
    ]
    assert train_main(argv, default_recipe="debug") != 0
    err = capsys.readouterr().err
    assert "eye_in_hand" in err and "'wrist'" in err and "model.target_view" in err


def test_a_strided_cache_is_refused(cached_dataset, tmp_path, capsys):
    ds, _ = cached_dataset
    strided = next((p for p in (ds / "caches").iterdir() if "-s2-" in p.name), None) or extra_cache(
        ds, "--frame-stride", "2"
    )
    assert open_cache(str(strided)).descriptor["frame_stride"] == 2
    argv = [*TRAIN, f"--data.roots={ds}", f"--data.caches={strided}", f"--out_dir={tmp_path / 'r'}"]
    assert train_main(argv, default_recipe="debug") != 0
    assert "frame_stride=2" in capsys.readouterr().err
