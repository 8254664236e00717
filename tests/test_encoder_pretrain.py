"""Encoder pretraining (`train/pretrain_encoder.py`): the recipe starts from the embedded encoder; 2 processes
under torchrun (DDP, gloo) train on replayed robosuite demos with simulator depth and cameras, resume exactly
after a stop, and export a checkpoint in the official key layout that `pipeline cache-vggt --checkpoint` and
`pipeline probe --checkpoint` load strictly (the cached tokens are the trained model's); --help,
--print-config and bad input.

Run as a script (`torchrun ... tests/test_encoder_pretrain.py SPEC.json`) it executes the runs of SPEC.json
one after another in the same processes, through the command line's own `main`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO

RES = 32  # rendered and model input size: a 2 x 2 patch grid


def losses(run_dir: Path) -> list[tuple[int, float]]:
    from train.metrics import read_metrics

    return [(m["step"], m["loss"]) for m in read_metrics(run_dir) if "loss" in m]


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """robosuite's Lift demos replayed at 32 px with depth (and the cameras the replay stores), 3 steps each."""
    from test_ingest_robosuite import lift_demo_file

    from pipeline.cli import main

    root = tmp_path_factory.mktemp("encoder")
    argv = ["ingest", "robosuite", str(lift_demo_file()), "--resolution", str(RES), "--limit-steps", "3"]
    argv += ["--cameras", "agentview:third_person,robot0_eye_in_hand:wrist", "--no-progress", "--depth"]
    assert main([*argv, "--out", str(root / "lift")]) == 0
    return root / "lift"


@pytest.fixture(scope="module")
def trained(replayed, tmp_path_factory):
    """One torchrun launch: a 4-step run, and the same run stopped after 2 steps then resumed."""
    root = tmp_path_factory.mktemp("encoder_runs")
    common = ["--config", "encoder_debug", f"--data.roots={replayed}", "--log.progress=false"]
    common += ["--checkpoint.keep_last=0"]
    runs = [
        [*common, f"--out_dir={root / 'full'}"],
        [*common, f"--out_dir={root / 'part'}", "--max_steps_per_run=2"],
        [*common, f"--out_dir={root / 'part'}"],
    ]
    (root / "spec.json").write_text(json.dumps(runs))
    torchrun = Path(sys.executable).with_name("torchrun")
    proc = subprocess.run(
        [
            str(torchrun),
            "--nproc_per_node=2",
            "--master_port=0",
            "--rdzv_backend=c10d",
            "--rdzv_endpoint=localhost:0",
            __file__,
            str(root / "spec.json"),
        ],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return root


def test_the_recipe_starts_from_the_embedded_encoder():
    from model.vggt_omega.embedded import build_embedded_with_heads, embedded_heads_config
    from train.encoder_recipes import EncoderModelConfig
    from train.encoder_trainer import build_model

    assert EncoderModelConfig().vggt_config() == embedded_heads_config()
    ours, embedded = build_model(EncoderModelConfig()).state_dict(), build_embedded_with_heads(0).state_dict()
    assert ours.keys() == embedded.keys() and all(torch.equal(ours[k], embedded[k]) for k in ours)
    with pytest.raises(ValueError, match="not divisible"):
        EncoderModelConfig(embed_dim=66)


def test_help_print_config_and_bad_overrides(capsys):
    from train.pretrain_encoder import main

    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "encoder_embedded" in text and "--data.roots" in text and "--loss.conf_alpha=0.2" in text
    assert main(["--config", "encoder_embedded", "--steps=7", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["steps"] == 7 and cfg["model"]["embed_dim"] == 64 and cfg["loss"]["camera_weight"] == 5.0
    assert main(["--config", "nope"]) == 2 and "unknown recipe" in capsys.readouterr().err
    assert main(["--data.resolution=40"]) == 2 and "multiple of 16" in capsys.readouterr().err
    assert main(["--parallel.mode=fsdp"]) == 2 and "DDP only" in capsys.readouterr().err


def test_data_without_depth_or_cameras_is_refused(tmp_path, capsys):
    from libero_fixtures import ingested_two_demos

    from train.pretrain_encoder import main

    plain = ingested_two_demos(tmp_path, size=32)  # LIBERO's processed layout: no depth, no MuJoCo cameras
    argv = ["--config", "encoder_debug", f"--data.roots={plain}", f"--out_dir={tmp_path / 'run'}"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(plain) in err and "has no ground-truth depth" in err and "agentview" in err
    assert not (tmp_path / "run" / "checkpoints").exists()
    assert main([*argv[:2], f"--data.roots={tmp_path / 'missing'}", argv[3]]) == 2
    assert "data.roots[0]" in capsys.readouterr().err


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_two_processes_resume_exactly_and_export_the_official_layout(trained):
    full, part = losses(trained / "full"), losses(trained / "part")
    assert [s for s, _ in full] == [1, 2, 3, 4] and part == full  # bitwise, across a stop and a restart
    assert all(np.isfinite(v) for _, v in full)
    a, b = trained / "full" / "encoder.safetensors", trained / "part" / "encoder.safetensors"
    assert a.read_bytes() == b.read_bytes()
    official = json.loads((REPO / "tests" / "artifacts" / "vggt_omega_1b_512_keys.json").read_text())
    from safetensors.torch import load_file

    assert set(load_file(str(a))) <= {k for k, _, _ in official}
    from train.metrics import read_metrics

    events = [m["message"] for m in read_metrics(trained / "part") if m.get("event") == "info"]
    assert any("resumed from" in m and "rng restored" in m for m in events)


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_the_export_caches_and_probes_through_the_official_loaders(trained, replayed, tmp_path):
    """cache-vggt --checkpoint: the tokens equal the trained model's (its final DCP checkpoint) on the same
    images; probe --checkpoint: the heads run with depth and camera errors against the stored ground truth."""
    from model.vggt_omega.encode import encode_timesteps
    from model.vggt_omega.preprocess import preprocess_views
    from pipeline.cache import open_cache
    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset
    from train.checkpoint import load_model_weights
    from train.encoder_recipes import EncoderModelConfig
    from train.encoder_trainer import build_model

    export = trained / "full" / "encoder.safetensors"
    argv = ["cache-vggt", str(replayed), "--checkpoint", str(export), "--resolution", str(RES)]
    assert main([*argv, "--dtype", "fp16", "--no-progress"]) == 0
    (cache_dir,) = sorted((replayed / "caches").iterdir())
    cache = open_cache(str(cache_dir))
    assert "geometry-trained" in cache.descriptor["encoder_note"]
    model = build_model(EncoderModelConfig())
    load_model_weights(trained / "full" / "checkpoints" / "step_00000004", model)
    model.eval()
    ds = ShardedDataset(str(replayed))
    views = cache.descriptor["view_order"]  # the wrist view first, as cache-vggt runs them
    images = preprocess_views([ds.frame(1, v, 2) for v in views], RES, 16)[None]  # [1, S, 3, H, W]
    patch, registers = encode_timesteps(model.aggregator, images, cache.layer, 0)
    stored_patch, stored_reg = cache.read_layers(1, 2)[cache.layer]
    torch.testing.assert_close(stored_patch.float(), patch[0], rtol=1e-3, atol=1e-3)  # fp16 storage
    torch.testing.assert_close(stored_reg.float(), registers[0], rtol=1e-3, atol=1e-3)

    out = tmp_path / "probe"
    argv = ["probe", str(replayed), "--checkpoint", str(export), "--resolution", str(RES), "--out", str(out)]
    assert main([*argv, "--episodes", "0,1", "--frames", "0,2"]) == 0
    summary = json.loads((out / "probe.json").read_text())
    assert "geometry-trained" in summary["note"]
    second = summary["views"][1]
    assert (
        summary["camera_error"][second]["frames"] == 4 and "rotation_deg" in summary["camera_error"][second]
    )
    assert set(summary["depth_error"]) == set(summary["views"])


if (
    __name__ == "__main__"
):  # torchrun tests/test_encoder_pretrain.py SPEC.json: the runs of the spec, in order
    from train.pretrain_encoder import main as pretrain_main

    for run_argv in json.loads(Path(sys.argv[1]).read_text()):
        code = pretrain_main(run_argv)
        if code != 0:
            raise SystemExit(f"run {run_argv} exited {code}")
