"""2-rank gloo runs under torchrun (one launch, several runs): DDP and FSDP2 exact resume, DDP vs FSDP2
losses, and an FSDP2 checkpoint of 2 ranks resumed on 1 rank covering the rest of the epoch."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO
from train_support import make_dataset, standin_config, standin_factory

from train.metrics import read_metrics
from train.trainer import run

TOL = 1e-5  # relative: FSDP2 reduce-scatter vs DDP all-reduce sum fp32 gradients in another order


def losses(out):
    return [(m["step"], m["loss"]) for m in read_metrics(out) if "loss" in m]


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_dist")
    ds = make_dataset(root)
    keep = "--checkpoint.keep_last=0"
    runs = [
        {"out": "ddp_full", "overrides": ["--parallel.mode=ddp"], "cache": True},
        {"out": "ddp_part", "overrides": ["--parallel.mode=ddp", "--max_steps_per_run=3"], "cache": True},
        {"out": "ddp_part", "overrides": ["--parallel.mode=ddp"], "cache": True},
        {"out": "fsdp_full", "overrides": ["--parallel.mode=fsdp"], "cache": True},
        {
            "out": "fsdp_part",
            "overrides": [
                "--parallel.mode=fsdp",
                "--max_steps_per_run=3",
                keep,
                "--checkpoint.async_save=true",
            ],
            "cache": True,
            "record": "ids",
        },
        {"out": "fsdp_part", "overrides": ["--parallel.mode=fsdp", keep], "cache": True},
    ]
    real = ["--steps=4", "--checkpoint.interval=2"]  # the real tiny GWM-VLA, not the stand-in
    runs.append(
        {
            "out": "real_ddp_lambda0",
            "overrides": ["--parallel.mode=ddp", *real, "--model.wm_loss_weight=0"],
            "cache": True,
            "real": True,
        }
    )  # lambda = 0 with a cache attached: the world model gets no grad
    for mode in ("ddp", "fsdp"):
        runs += [
            {
                "out": f"real_{mode}_full",
                "overrides": [f"--parallel.mode={mode}", *real],
                "cache": True,
                "real": True,
            },
            {
                "out": f"real_{mode}_part",
                "overrides": [f"--parallel.mode={mode}", *real, "--max_steps_per_run=2"],
                "cache": True,
                "real": True,
            },
            {
                "out": f"real_{mode}_part",
                "overrides": [f"--parallel.mode={mode}", *real],
                "cache": True,
                "real": True,
            },
        ]
    for r in runs:
        r["out"] = str(root / r["out"])
        if "record" in r:
            r["record"] = str(root / r["record"])
    (root / "spec.json").write_text(json.dumps({"ds": str(ds), "runs": runs}))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = Path(sys.executable).with_name("torchrun")
    out = subprocess.run(
        [
            str(torchrun),
            "--nproc_per_node=2",
            "--master_port=0",
            "--rdzv_backend=c10d",
            "--rdzv_endpoint=localhost:0",
            str(REPO / "tests" / "train_support.py"),
            str(root / "spec.json"),
        ],
        env=env,
        check=False,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-5000:]
    return root, ds


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_ddp_and_fsdp_resume_exactly_and_agree(launched):
    root, _ = launched
    for mode in ("ddp", "fsdp"):
        full = losses(root / f"{mode}_full")
        assert len(full) == 6
        assert losses(root / f"{mode}_part") == full  # bitwise
    ddp, fsdp = losses(root / "ddp_full"), losses(root / "fsdp_full")
    for (_, a), (_, b) in zip(ddp, fsdp, strict=True):
        assert abs(a - b) <= TOL * abs(a)
    assert all("loss_wm" in m for m in read_metrics(root / "fsdp_full") if "loss" in m)
    resumed = [m["message"] for m in read_metrics(root / "fsdp_part") if m.get("event") == "info"]
    assert any("saved by 2 ranks, now 2" in m for m in resumed)


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_the_real_tiny_model_resumes_exactly_under_ddp_and_fsdp2(launched):
    root, _ = launched
    for mode in ("ddp", "fsdp"):
        full = losses(root / f"real_{mode}_full")
        assert [s for s, _ in full] == [1, 2, 3, 4]
        assert losses(root / f"real_{mode}_part") == full  # bitwise, across a stop and a restart
        recs = [m for m in read_metrics(root / f"real_{mode}_full") if "loss" in m]
        assert all(m["loss_wm"] > 0 for m in recs)  # the world-model loss is on
    ddp, fsdp = losses(root / "real_ddp_full"), losses(root / "real_fsdp_full")
    for (_, a), (_, b) in zip(ddp, fsdp, strict=True):
        assert abs(a - b) <= 1e-4 * abs(a)
    zero = [m for m in read_metrics(root / "real_ddp_lambda0") if "loss" in m]  # lambda = 0 under DDP
    assert [m["step"] for m in zero] == [1, 2, 3, 4]
    assert all(m["loss"] == m["loss_action"] and m["loss_wm"] > 0 for m in zero)  # reported, not trained


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_two_rank_checkpoint_resumes_on_one_rank_and_covers_the_epoch(launched, tmp_path):
    root, ds = launched
    before = []
    for rank in (0, 1):
        for line in (root / f"ids.rank{rank}").read_text().splitlines():
            before += [tuple(p) for p in json.loads(line)]
    assert len(before) == 3 * 2 * 2  # 3 steps x 2 ranks x batch 2, disjoint
    ckpt = root / "fsdp_part" / "checkpoints" / "step_00000003"
    # 32 windows: 12 consumed on 2 ranks, the remaining 20 take 10 single-rank steps of batch 2
    cfg = standin_config(ds, tmp_path / "one", "--steps=13", f"--checkpoint.resume={ckpt}")
    from train_support import SyntheticCache

    from pipeline.dataset import ShardedDataset

    lengths = ShardedDataset(str(ds)).lengths
    cache = [SyntheticCache(lengths, cfg.model.world_model.num_patches, cfg.model.world_model.token_dim)]
    record = tmp_path / "ids1"
    result = run(cfg, standin_factory(record=str(record)), cache)
    assert (result["start_step"], result["step"]) == (3, 13)
    after = [tuple(p) for line in Path(f"{record}.rank0").read_text().splitlines() for p in json.loads(line)]
    everything = {(e, t) for e, n in enumerate(lengths.tolist()) for t in range(n)}
    assert len(after) == 20 and sorted(before + after) == sorted(everything)
    info = [m["message"] for m in read_metrics(tmp_path / "one") if m.get("event") == "info"]
    assert any("saved by 2 ranks, now 1; rng restored" in m for m in info)
