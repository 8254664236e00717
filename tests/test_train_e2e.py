"""The real GWM-VLA tiny model through the `debug` recipe: L_action + L_wm with a synthetic VGGT cache,
exact resume, export -> load_policy -> the same predict_action_chunk, and the CLI entry on a real dataset."""

import json

import numpy as np
import pytest
import torch
from train_support import SyntheticCache, make_dataset

from model.gwm_vla import load_policy  # the one reader of exported policies (sim_eval's too)
from train.export import export_policy
from train.metrics import read_metrics
from train.overrides import apply_overrides
from train.plot import curves, plot_runs
from train.recipes import debug
from train.trainer import run


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train_e2e"))


def config(ds, out, *extra):
    return apply_overrides(
        debug(),
        [
            f"--data.roots={ds}",
            f"--out_dir={out}",
            "--log.progress=false",
            "--steps=4",
            "--checkpoint.interval=2",
            "--data.batch_size=2",
            *extra,
        ],
    )


@pytest.mark.slow  # three training runs and an export: 80 s here
def test_debug_recipe_resumes_exactly_and_exports_the_same_policy(ds, tmp_path):
    from pipeline.dataset import ShardedDataset

    cfg = config(ds, tmp_path / "full")
    wm = cfg.model.world_model
    cache = [SyntheticCache(ShardedDataset(str(ds)).lengths, wm.num_patches, wm.token_dim)]
    run(cfg, caches=cache)
    run(config(ds, tmp_path / "part", "--max_steps_per_run=2"), caches=cache)
    part = run(config(ds, tmp_path / "part"), caches=cache)

    def seq(out):
        return [
            (m["step"], m["loss"], m["loss_action"], m["loss_wm"]) for m in read_metrics(out) if "loss" in m
        ]

    assert len(seq(tmp_path / "full")) == 4 and seq(tmp_path / "part") == seq(tmp_path / "full")
    rec = next(m for m in read_metrics(tmp_path / "full") if "loss" in m)
    assert rec["loss"] == pytest.approx(
        rec["loss_action"] + cfg.model.wm_loss_weight * rec["loss_wm"], rel=1e-5
    )
    assert (tmp_path / "full" / "tensorboard").is_dir()  # TensorBoard is installed in this environment

    policy_dir = export_policy(tmp_path / "part" / "checkpoints", tmp_path / "policy")
    assert json.loads((policy_dir / "config.json").read_text())["step"] == 4
    stats = json.loads((policy_dir / "stats.json").read_text())
    assert stats == json.loads((ds / "stats.json").read_text())
    policy = load_policy(policy_dir)
    trained = part["model"].eval()
    for a, b in zip(trained.state_dict().items(), policy.state_dict().items(), strict=True):
        assert a[0] == b[0] and torch.equal(a[1], b[1])
    obs = {
        "observation.images.agentview": np.full((32, 32, 3), 90, np.uint8),
        "observation.images.eye_in_hand": np.full((32, 32, 3), 160, np.uint8),
        "observation.state": np.linspace(-1, 1, 15, dtype=np.float32),
        "task": "put the bowl on the plate",
    }
    trained.reset(seed=3)
    policy.reset(seed=3)
    expected = trained.predict_action_chunk(obs)
    assert expected.shape == (4, 7) and np.array_equal(policy.predict_action_chunk(obs), expected)

    png = plot_runs([tmp_path / "full"], tmp_path / "loss.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert curves(tmp_path / "full")["loss_wm"][1] == [s[3] for s in seq(tmp_path / "full")]


def test_pretrain_entry_without_cache_turns_wm_loss_off(ds, tmp_path, capsys):
    from train.cli import main  # in-process: the script wrapper itself is run in test_train_config.py

    argv = [
        "--config",
        "debug",
        f"--data.roots={ds}",
        f"--out_dir={tmp_path / 'cli'}",
        "--steps=2",
        "--log.progress=false",
        "--log.tensorboard=false",
    ]
    assert main(argv, default_recipe="debug") == 0
    assert "world-model loss OFF" in capsys.readouterr().out
    recs = [m for m in read_metrics(tmp_path / "cli") if "loss" in m]
    assert [r["step"] for r in recs] == [1, 2] and all("loss_wm" not in r for r in recs)
    assert (tmp_path / "cli" / "checkpoints" / "latest").read_text().strip() == "step_00000002"
    assert main([*argv[:2], f"--data.roots={tmp_path / 'nope'}", f"--out_dir={tmp_path / 'x'}"], "debug") == 2
    assert f"dataset directory {tmp_path / 'nope'} does not exist" in capsys.readouterr().err
