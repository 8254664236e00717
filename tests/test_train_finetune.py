"""The paper's recipe across embodiments: pretrain on a DROID-shaped dataset (8-d state, 8-d action, three
views) -> fine-tune on a LIBERO-shaped one (15-d state, 7-d action, two views) with
`--checkpoint.init_from`, through the real trainer and the real tiny GWM-VLA.

What transfers: the VLM, the latent-action queries, the world model and the head trunk, exactly. What
starts fresh: the state/action projections of the head (their shapes follow the robot), named in the log.
The normaliser never transfers: the fine-tune dataset's statistics win, also when the dims match."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _droid_fixtures import droid_path, rlds_episode, write_rlds
from train_support import SyntheticCache, make_dataset

from pipeline.dataset import ShardedDataset
from train.checkpoint import CheckpointError, read_meta, transfer_model_weights
from train.export import export_policy
from train.overrides import apply_overrides
from train.recipes import debug
from train.trainer import gwm_vla_factory, run

FRESH = {
    "action_head.state_proj.weight",
    "action_head.action_in.weight",
    "action_head.out.weight",
    "action_head.out.bias",
}  # state_proj.bias / action_in.bias are [w]: the same shape, they transfer


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from pipeline.cli import main

    root = tmp_path_factory.mktemp("finetune")
    rng = np.random.default_rng(3)
    eps = [
        rlds_episode(rng, n, file_path=droid_path("ILIAD", "success", "2023-07-12", f"ts{i}"), seed=i)
        for i, n in enumerate((9, 7, 8))
    ]
    write_rlds(root / "droid" / "1.0.1" / "droid-train.tfrecord-00000-of-00001", eps)
    droid = root / "droid_ds"
    assert main(["ingest", "droid", str(root / "droid" / "1.0.1"), "--out", str(droid), "--no-progress"]) == 0
    return droid, make_dataset(root)


def config(ds, out, *extra):
    return apply_overrides(
        debug(),
        [
            f"--data.roots={ds}",
            f"--out_dir={out}",
            "--log.progress=false",
            "--log.tensorboard=false",
            "--steps=2",
            "--checkpoint.interval=2",
            "--data.batch_size=2",
            *extra,
        ],
    )


def cache_for(ds, cfg):
    wm = cfg.model.world_model
    return [SyntheticCache(ShardedDataset(str(ds)).lengths, wm.num_patches, wm.token_dim)]


@pytest.fixture(scope="module")
def pretrained(data, tmp_path_factory):
    droid, _ = data
    out = tmp_path_factory.mktemp("pretrain")
    cfg = config(droid, out)
    result = run(cfg, caches=cache_for(droid, cfg))
    ckpt = out / "checkpoints" / "step_00000002"
    return ckpt, {k: v.clone() for k, v in result["model"].state_dict().items()}


def test_droid_pretrain_fine_tunes_on_libero_through_the_trainer(data, pretrained, tmp_path):
    droid, libero = data
    ckpt, source = pretrained
    saved = read_meta(ckpt)["config"]["model"]
    assert (saved["state_dim"], saved["action_dim"]) == (8, 8)  # sizes came from the DROID data

    cfg = config(libero, tmp_path / "ft", f"--checkpoint.init_from={ckpt}")
    # the model the trainer builds, before any step: transfer_model_weights on the same factory and seed
    torch.manual_seed(cfg.seed)
    stats = json.loads((libero / "stats.json").read_text())
    fresh_cfg = apply_overrides(debug(), ["--model.state_dim=15", "--model.action_dim=7"]).model
    model = gwm_vla_factory(fresh_cfg, stats)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    notes = transfer_model_weights(ckpt, model)
    after = model.state_dict()
    for key, tensor in after.items():
        if key.startswith("normalizer."):
            torch.testing.assert_close(tensor, before[key], msg=key)  # this dataset's statistics
        elif key in FRESH:
            assert source[key].shape != tensor.shape
            torch.testing.assert_close(tensor, before[key], msg=key)  # fresh init, not the checkpoint's
        else:
            torch.testing.assert_close(tensor, source[key], rtol=0, atol=0, msg=key)  # transferred exactly
    np.testing.assert_allclose(
        after["normalizer.state_offset"].numpy(), stats["observation.state"]["mean"], rtol=1e-6
    )
    fresh_line = next(n for n in notes if n.startswith("re-initialised"))
    assert all(key in fresh_line for key in FRESH)
    assert "action_head.state_proj.weight (32, 8) -> (32, 15)" in fresh_line

    result = run(cfg, caches=cache_for(libero, cfg))  # the whole fine-tune run, 2 steps
    assert result["step"] == 2 and any(n.startswith("re-initialised") for n in result["notes"])
    tuned = read_meta(tmp_path / "ft" / "checkpoints" / "step_00000002")["config"]["model"]
    assert (tuned["state_dim"], tuned["action_dim"]) == (15, 7)


def test_dataset_statistics_win_when_the_dims_match(data, pretrained, tmp_path):
    """A LIBERO -> LIBERO fine-tune (same dims): the checkpoint's normaliser must not replace this run's."""
    _, libero = data
    cfg = config(libero, tmp_path / "a")
    trained = run(cfg, caches=cache_for(libero, cfg))["model"].cfg  # with the sizes the data set
    policy = export_policy(tmp_path / "a" / "checkpoints", tmp_path / "policy")  # safetensors path
    stats = json.loads((libero / "stats.json").read_text())
    shifted = json.loads(json.dumps(stats))
    for feature in ("observation.state", "action"):
        shifted[feature]["mean"] = [m + 5.0 for m in stats[feature]["mean"]]
    model = gwm_vla_factory(trained, shifted)
    transfer_model_weights(policy, model)
    np.testing.assert_allclose(
        model.normalizer.action_offset.numpy(), np.asarray(stats["action"]["mean"]) + 5.0, rtol=1e-6
    )


def test_a_trunk_shape_mismatch_is_refused_naming_the_tensor(pretrained):
    ckpt, _ = pretrained
    other = apply_overrides(
        debug(), ["--model.state_dim=8", "--model.action_dim=8", "--model.action_head.width=48"]
    ).model
    model = gwm_vla_factory(other, None)
    with pytest.raises(CheckpointError, match=r"action_head\..*has shape .* only action_head.state_proj"):
        transfer_model_weights(ckpt, model)
