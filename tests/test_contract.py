"""common/contract.py's cache id (built by `pipeline cache-vggt`, read back by scripts/main_job.py) and
common/ranks.py's launcher environment."""

from __future__ import annotations

import pytest

from common.contract import CacheId, build_cache_id, parse_cache_id
from common.ranks import distributed_rank

MULTI = CacheId("vggt-omega", "0123456789ab", (4, 11, 23), 512, "wrist", 2, 3, "int8")


def test_cache_id_is_the_documented_name_and_parses_back():
    # docs/format.md: <encoder>-<sha256[:12]>-L<layer>[+<layer>...]-r<R>-<view>-pool<k>-s<stride>-<dtype>
    assert build_cache_id(MULTI) == "vggt-omega-0123456789ab-L4+11+23-r512-wrist-pool2-s3-int8"
    single = CacheId("vggt-omega-embedded", "fedcba987654", (3,), 64, "eye_in_hand", 1, 1, "bf16")
    assert build_cache_id(single) == "vggt-omega-embedded-fedcba987654-L3-r64-eye_in_hand-pool1-s1-bf16"
    for cid in (MULTI, single, CacheId("vggt-omega", "00aa00aa00aa", (0,), 16, "front-left", 1, 1, "bf16")):
        assert parse_cache_id(build_cache_id(cid)) == cid


@pytest.mark.parametrize(
    "name", ["vggt-omega-0123456789ab-L3-r64-x", "lock", "vggt-omega-0123456789ab-L3-r64-wrist-pool1-s1-"]
)
def test_a_folder_that_is_not_a_cache_id_parses_to_none(name):
    assert parse_cache_id(name) is None


def test_distributed_rank_reads_torchrun_then_slurm(monkeypatch):
    for var in ("RANK", "WORLD_SIZE", "SLURM_PROCID", "SLURM_NTASKS"):
        monkeypatch.delenv(var, raising=False)
    assert distributed_rank() == (0, 1)
    monkeypatch.setenv("SLURM_PROCID", "2")
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert distributed_rank() == (2, 4)
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "3")
    assert distributed_rank() == (1, 3)  # torchrun's variables first
    monkeypatch.setenv("RANK", "3")
    with pytest.raises(ValueError, match="bad RANK=3 for WORLD_SIZE=3"):
        distributed_rank()
