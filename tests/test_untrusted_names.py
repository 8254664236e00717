"""File names read from a dataset or cache (manifest.json `file`, episodes.jsonl `shard`, cache.json `files`)
must be names the writers make, inside their directory: `..`, absolute paths, fsspec protocol switches and
symlinks out are refused with a message naming the file and the entry, by the reader and by `pipeline verify`."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from conftest import cache_vggt, ingest_libero

from pipeline.cache import TokenCache
from pipeline.cli import main as pipeline_main
from pipeline.dataset import ShardedDataset
from pipeline.schema import FormatError

BAD_NAMES = [
    "../outside.gwms",
    "../../../../etc/passwd",
    "/etc/passwd",
    "shards/../../x-000.gwms",
    "memory://x/shards/a-000.gwms",
    "shards/.hidden-000.gwms",
    "shards/a-000.gwms::s3://b/c",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    ds = ingest_libero(tmp_path_factory.mktemp("names") / "ds", [5, 4])
    cache_vggt(ds, "--dtype", "int8")
    return ds


def copy_of(ds, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(ds, out, symlinks=True)
    return out


def edit_json(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize("bad", BAD_NAMES)
def test_manifest_file_names_outside_the_dataset_are_refused(dataset, tmp_path, bad, capsys):
    ds = copy_of(dataset, tmp_path)
    (tmp_path / "outside.gwms").write_bytes(
        (ds / json.loads((ds / "manifest.json").read_text())["shards"][0]["file"]).read_bytes()
    )  # a real shard outside: must still not be read
    edit_json(ds / "manifest.json", lambda m: m["shards"][0].update(file=bad))
    with pytest.raises(
        FormatError, match=r"manifest\.json shards\[0\]\.file: file name .* not one this project writes"
    ):
        ShardedDataset(str(ds))
    assert pipeline_main(["verify", str(ds), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "manifest.json" in err and repr(bad) in err


@pytest.mark.parametrize("bad", BAD_NAMES[:3])
def test_episode_shard_names_outside_the_dataset_are_refused(dataset, tmp_path, bad):
    ds = copy_of(dataset, tmp_path)
    lines = (ds / "episodes.jsonl").read_text().splitlines()
    first = json.loads(lines[1])
    first["shard"] = bad
    lines[1] = json.dumps(first)
    (ds / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"episodes\.jsonl line 2 'shard'"):
        ShardedDataset(str(ds))


MERGED = ("dataset.json", "manifest.json", "episodes.jsonl", "stats.json", "ingest_report.json")


@pytest.mark.parametrize("field", ["shards", "episodes"])
@pytest.mark.parametrize("bad", BAD_NAMES)
def test_merge_refuses_sidecar_names_outside_the_dataset_and_writes_nothing(
    dataset, tmp_path, capsys, bad, field
):
    ds = copy_of(dataset, tmp_path)
    for name in MERGED:  # a partitioned ingest before its merge
        (ds / name).unlink()
    (side,) = (ds / "shards").glob("*.task.json")
    key = "file" if field == "shards" else "shard"
    edit_json(side, lambda d: d[field][0].update({key: bad}))
    assert pipeline_main(["merge", str(ds)]) == 2
    err = capsys.readouterr().err
    assert f"{side} {field}[0].{'file' if field == 'shards' else 'shard'}" in err and repr(bad) in err, err
    assert not any((ds / name).exists() for name in MERGED)


def test_merge_refuses_an_episode_in_a_shard_its_task_did_not_write(dataset, tmp_path, capsys):
    ds = copy_of(dataset, tmp_path)
    for name in MERGED:
        (ds / name).unlink()
    (side,) = (ds / "shards").glob("*.task.json")
    edit_json(side, lambda d: d["episodes"][1].update(shard="shards/other_task-000.gwms"))
    assert pipeline_main(["merge", str(ds)]) == 2
    assert "episodes[1].shard" in capsys.readouterr().err
    assert not any((ds / name).exists() for name in MERGED)
    untouched = tmp_path / "untouched"
    shutil.copytree(dataset, untouched)
    assert pipeline_main(["merge", str(untouched)]) == 0


def test_a_shard_symlinked_out_of_the_dataset_is_refused(dataset, tmp_path):
    ds = copy_of(dataset, tmp_path)
    name = json.loads((ds / "manifest.json").read_text())["shards"][0]["file"]
    outside = tmp_path / "elsewhere.gwms"
    shutil.move(ds / name, outside)
    os.symlink(outside, ds / name)
    with pytest.raises(FormatError, match="outside .*symlink"):
        ShardedDataset(str(ds))
    inside = ds / "shards" / "real.bin"  # a symlink that stays inside the directory is fine
    shutil.move(outside, inside)
    os.unlink(ds / name)
    os.symlink(inside, ds / name)
    assert len(ShardedDataset(str(ds)).episodes) == 2


@pytest.mark.parametrize(
    "bad", ["../../outside.tokens", "/etc/passwd", "sub/x.tokens", "memory://x/a.tokens"]
)
def test_cache_file_names_outside_the_cache_are_refused(dataset, tmp_path, bad):
    ds = copy_of(dataset, tmp_path)
    (cache_dir,) = (ds / "caches").iterdir()
    edit_json(cache_dir / "cache.json", lambda d: d["files"][0].update(file=bad))
    with pytest.raises(FormatError, match=r"cache\.json files\[0\]\.file: file name"):
        TokenCache(ShardedDataset(str(ds)), str(cache_dir))
