"""The cache stage meets the trainer: a real `pipeline cache-vggt` cache (reduced official VGGT-Omega model)
attached through `--data.caches` turns the world-model loss on, and a cache of another dataset is refused."""

import shutil

import pytest
from conftest import artifact
from libero_fixtures import write_libero_file

from pipeline.cache import open_cache
from pipeline.cli import main as pipeline_main
from pipeline.schema import FormatError
from train.cli import main as train_main
from train.metrics import read_metrics


@pytest.fixture(scope="module")
def cached_dataset(tmp_path_factory):
    fixture = artifact("vggt_omega_parity_a")
    root = tmp_path_factory.mktemp("cache_to_train")
    write_libero_file(root / "src" / "a_demo.hdf5", num_demos=2, lengths=[6, 5], size=32)
    ds = root / "ds"
    assert pipeline_main(["ingest", "libero", str(root / "src"), "--out", str(ds), "--no-progress"]) == 0
    assert pipeline_main(["cache-vggt", str(ds), "--checkpoint", str(fixture / "weights.safetensors"), "--config",
                          str(fixture / "config.json"), "--resolution", "64", "--dtype", "int8", "--no-progress"]) == 0
    (cache_dir,) = (ds / "caches").iterdir()
    return ds, cache_dir


def test_trainer_uses_a_real_cache(cached_dataset, tmp_path, capsys):
    ds, cache_dir = cached_dataset
    cache = open_cache(str(cache_dir))
    assert cache.layer == 3 and list(cache.episode_lengths) == [6, 5]
    argv = ["--config", "debug", f"--data.roots={ds}", f"--data.caches={cache_dir}", f"--out_dir={tmp_path / 'run'}",
            "--steps=2", "--log.progress=false", "--log.tensorboard=false", "--data.batch_size=2",
            "--model.vggt_layer=3", "--model.world_model.token_dim=128", "--model.world_model.num_patches=16"]
    assert train_main(argv, default_recipe="debug") == 0
    assert "world-model loss OFF" not in capsys.readouterr().out
    recs = [m for m in read_metrics(tmp_path / "run") if "loss" in m]
    assert [r["step"] for r in recs] == [1, 2] and all(r["loss_wm"] > 0 for r in recs)


def test_cache_of_another_dataset_is_refused(cached_dataset, tmp_path):
    ds, cache_dir = cached_dataset
    write_libero_file(tmp_path / "src" / "b_demo.hdf5", num_demos=2, lengths=[6, 5], size=32, seed=9)
    other = tmp_path / "other"
    assert pipeline_main(["ingest", "libero", str(tmp_path / "src"), "--out", str(other), "--no-progress"]) == 0
    shutil.copytree(cache_dir, other / "caches" / cache_dir.name)
    with pytest.raises(FormatError, match="another dataset"):
        open_cache(str(other / "caches" / cache_dir.name))


def test_trainer_refuses_a_cache_of_another_root(cached_dataset, tmp_path):
    ds, cache_dir = cached_dataset
    write_libero_file(tmp_path / "src" / "c_demo.hdf5", num_demos=2, lengths=[6, 5], size=32, seed=3)
    other = tmp_path / "other"
    assert pipeline_main(["ingest", "libero", str(tmp_path / "src"), "--out", str(other), "--no-progress"]) == 0
    argv = ["--config", "debug", f"--data.roots={other}", f"--data.caches={cache_dir}", f"--out_dir={tmp_path / 'r'}",
            "--steps=1", "--log.progress=false", "--log.tensorboard=false", "--model.vggt_layer=3",
            "--model.world_model.token_dim=128", "--model.world_model.num_patches=16"]
    assert train_main(argv, default_recipe="debug") != 0
