"""GWM-VLA composition: the loss L = L_action + lambda L_wm, gradients, normalisation, predict_action_chunk."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.configs import get_config, tiny_config
from model.gwm_vla import GWMVLA
from model.processor import Normalizer

CFG = tiny_config()
T, DA, DS = CFG.horizon, CFG.action_dim, CFG.state_dim
P, D = CFG.world_model.num_patches, CFG.world_model.token_dim
STATE_MEAN, STATE_STD = np.linspace(-1, 1, DS), np.linspace(0.5, 2, DS)
ACTION_MEAN, ACTION_STD = np.linspace(-3, 3, DA), np.linspace(0.1, 4, DA)
STATS = {
    "observation.state": {
        "mean": STATE_MEAN.tolist(),
        "std": STATE_STD.tolist(),
        "q01": (STATE_MEAN - 2).tolist(),
        "q99": (STATE_MEAN + 2).tolist(),
    },
    "action": {
        "mean": ACTION_MEAN.tolist(),
        "std": ACTION_STD.tolist(),
        "q01": (ACTION_MEAN - ACTION_STD).tolist(),
        "q99": (ACTION_MEAN + 3 * ACTION_STD).tolist(),
    },
}


def make_batch(batch: int = 2, seed: int = 0, cache: bool = True, prefix: str = "wm.") -> dict:
    g = torch.Generator().manual_seed(seed)
    out = {
        "observation.images.wrist": torch.randint(0, 256, (batch, 48, 64, 3), dtype=torch.uint8, generator=g),
        "observation.images.agentview": torch.randint(
            0, 256, (batch, 48, 64, 3), dtype=torch.uint8, generator=g
        ),
        "observation.state": torch.randn(batch, DS, generator=g) * torch.tensor(STATE_STD)
        + torch.tensor(STATE_MEAN),
        "action": (
            torch.randn(batch, T, DA, generator=g) * torch.tensor(ACTION_STD) + torch.tensor(ACTION_MEAN)
        ),
        "action_is_pad": torch.zeros(batch, T, dtype=torch.bool),
        "task": [f"pick up object {i}" for i in range(batch)],
    }
    out["action_is_pad"][0, -1] = True
    if cache:
        out[prefix + "patch_tokens"] = torch.randn(batch, T + 1, P, D, generator=g)
        out[prefix + "register_tokens"] = torch.randn(batch, T, 17, D, generator=g)
        out[prefix + "is_pad"] = torch.zeros(batch, T + 1, dtype=torch.bool)
    return out


def make_model(seed: int = 0, **overrides) -> GWMVLA:
    torch.manual_seed(seed)
    return GWMVLA(dataclasses.replace(tiny_config(), **overrides), STATS)


def test_tiny_forward_backward_loss_decreases():
    model = make_model()
    batch = make_batch()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, foreach=True)
    losses = []
    for _ in range(8):
        torch.manual_seed(123)  # the same noise and gamma every step: a fixed objective
        loss, metrics = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        assert loss.item() == pytest.approx(
            (metrics["loss_action"] + CFG.wm_loss_weight * metrics["loss_wm"]).item(), rel=1e-5
        )
    assert losses[-1] < 0.8 * losses[0], losses


def test_both_losses_reach_queries_and_vlm_and_lambda_zero_freezes_world_model():
    model = make_model()
    batch = make_batch()
    latent, cond = model.encode(batch)
    state = model.processor.state(batch, model.device)
    actions, is_pad = model.processor.actions(batch, model.device)
    loss_action = model.action_head.loss(actions, is_pad, cond, state)
    loss_wm = model.world_model_loss(latent, model.world_model_targets(batch))
    shared = [
        model.vlm.queries,
        model.vlm.backbone.language_model.layers[0].mlp.down_proj.weight,
        model.vlm.backbone.visual.blocks[0].attn.qkv.weight,
    ]
    for loss in (loss_action, loss_wm):
        grads = torch.autograd.grad(loss, shared, retain_graph=True)
        assert all(g.abs().sum() > 0 for g in grads)
    # lambda = 0: L = L_action exactly and the world model gets no gradient at all
    model0 = make_model(wm_loss_weight=0.0)
    torch.manual_seed(5)
    loss, metrics = model0(batch)
    loss.backward()
    assert loss.item() == metrics["loss_action"].item() and "loss_wm" in metrics
    assert all(p.grad is None for p in model0.world_model.parameters())
    assert model0.vlm.queries.grad is not None


def test_missing_cache_with_positive_lambda_is_an_error():
    model = make_model()
    with pytest.raises(KeyError, match="wm_loss_weight"):
        model(make_batch(cache=False))
    loss, metrics = make_model(wm_loss_weight=0.0)(make_batch(cache=False))
    assert "loss_wm" not in metrics and torch.isfinite(loss)


def test_mixed_target_view_picks_the_cache_per_sample():
    wrist, third = make_batch(seed=1), make_batch(seed=2)
    mixed = {k: v for k, v in wrist.items() if not k.startswith("wm.")}
    for role, source in (("wrist", wrist), ("third_person", third)):
        for name in ("patch_tokens", "register_tokens", "is_pad"):
            mixed[f"wm.{role}.{name}"] = source[f"wm.{name}"]
    single = make_model()
    results = {}
    for prob in (1.0, 0.0):
        model = make_model(target_view="mixed", mixed_wrist_prob=prob)
        model.load_state_dict(single.state_dict())
        torch.manual_seed(9)
        results[prob] = model(mixed)[1]["loss_wm"]
    for prob, source in ((1.0, wrist), (0.0, third)):
        torch.manual_seed(9)
        expected = single({**mixed, **{k: v for k, v in source.items() if k.startswith("wm.")}})[1]["loss_wm"]
        assert results[prob].item() == pytest.approx(expected.item(), rel=1e-5)
    assert results[1.0].item() != pytest.approx(results[0.0].item(), rel=1e-3)


def test_embodied_variant_conditions_the_head_on_extra_queries():
    model = make_model(conditioning="embodied")
    assert model.vlm.queries.shape[0] == T * CFG.queries_per_step + CFG.num_embodied_queries
    batch = make_batch()
    with torch.no_grad():
        latent, cond = model.encode(batch)
        hidden = model.vlm(model.processor.vlm_inputs(batch))
    assert latent.shape == (2, T, CFG.queries_per_step, model.vlm.hidden_size)
    torch.testing.assert_close(cond, hidden[:, -CFG.num_embodied_queries :])
    torch.testing.assert_close(latent.flatten(1, 2), hidden[:, : T * CFG.queries_per_step])


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_normalizer_matches_formulas_and_inverts(mode):
    norm = Normalizer(DS, DA, mode)
    norm.set_stats(STATS)
    x = torch.randn(5, DA, dtype=torch.float64)
    a = STATS["action"]
    if mode == "mean_std":
        expected = (x - torch.tensor(a["mean"])) / torch.tensor(a["std"])
    else:
        q01, q99 = torch.tensor(a["q01"]), torch.tensor(a["q99"])
        expected = 2 * (x - q01) / (q99 - q01) - 1
    torch.testing.assert_close(norm.normalize_action(x), expected.float(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        norm.unnormalize_action(norm.normalize_action(x)), x.float(), atol=1e-5, rtol=1e-5
    )
    with pytest.raises(KeyError, match="observation.state"):
        Normalizer(DS, DA, mode).set_stats({"action": a})
    with pytest.raises(RuntimeError, match="statistics"):
        Normalizer(DS, DA, mode).normalize_state(torch.zeros(DS))


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_predict_action_chunk_returns_robot_units(mode):
    model = make_model(normalization=mode)
    head_out = model.action_head.out
    velocity = torch.linspace(-1, 1, DA)
    with torch.no_grad():  # v = constant c: the Euler sample is eps + c in normalised units
        head_out.weight.zero_()
        head_out.bias.copy_(velocity)
    batch = make_batch(batch=1)
    observation = {k: (v[0].numpy() if isinstance(v, torch.Tensor) else v[0]) for k, v in batch.items()}
    model.reset(seed=11)
    chunk = model.predict_action_chunk(observation)
    assert isinstance(chunk, np.ndarray) and chunk.dtype == np.float32 and chunk.shape == (T, DA)
    eps = torch.randn(1, T, DA, generator=torch.Generator().manual_seed(11))[0]
    normalised = eps + velocity
    a = STATS["action"]
    if mode == "mean_std":
        expected = normalised * torch.tensor(a["std"]) + torch.tensor(a["mean"])
    else:
        q01, q99 = torch.tensor(a["q01"]), torch.tensor(a["q99"])
        expected = (normalised + 1) / 2 * (q99 - q01) + q01
    np.testing.assert_allclose(chunk, expected.numpy(), atol=1e-4, rtol=1e-4)
    model.reset(seed=11)
    np.testing.assert_array_equal(model.predict_action_chunk(observation), chunk)  # reset reseeds


def test_stats_travel_in_the_state_dict():
    """The statistics and their "set" flag come with load_state_dict (the host's flag follows the buffer), and a
    model without statistics refuses to normalise, also after loading another one without."""
    model = make_model()
    restored = GWMVLA(tiny_config())  # no stats: a checkpoint follows
    x = torch.randn(3, DA)
    with pytest.raises(RuntimeError, match="no dataset statistics"):
        restored.normalizer.normalize_action(x)
    restored.load_state_dict(GWMVLA(tiny_config()).state_dict())
    with pytest.raises(RuntimeError, match="no dataset statistics"):
        restored.normalizer.normalize_action(x)
    restored.load_state_dict(model.state_dict())
    torch.testing.assert_close(restored.normalizer.normalize_action(x), model.normalizer.normalize_action(x))


def test_a_training_step_reads_nothing_back_from_the_device():
    """Every parameter and buffer on the meta device, where any host read of a device tensor raises (item,
    bool, tolist, a boolean index's nonzero, repeat_interleave without a size): the training forward (image
    shift, state dropout, the world model on its cache) and backward run, with the batch as the loader gives it
    (host tensors, which forward moves itself)."""
    model = make_model(image_shift=2, state_dropout=0.5).to("meta").train()
    loss, metrics = model(make_batch())
    assert loss.device.type == "meta" and set(metrics) == {"loss", "loss_action", "loss_wm"}
    loss.backward()
    assert model.vlm.queries.grad is not None and next(model.world_model.parameters()).grad is not None


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="target_view"):
        dataclasses.replace(tiny_config(), target_view="left")
    with pytest.raises(KeyError, match="unknown model config"):
        get_config("huge")


def test_activation_checkpointing_recomputes_blocks_with_identical_gradients():
    """The one switch (parallel.activation_checkpointing, applied from outside by train.distributed) wraps the
    VLM decoder and ViT blocks, the world-model blocks and the head blocks: each runs again in backward and the
    gradients are those of the plain model."""
    from train.distributed import apply_activation_checkpointing

    batch = make_batch()
    results = {}
    for enabled in (False, True):
        model = make_model()
        if enabled:
            assert apply_activation_checkpointing(model) > 0
        lists = [
            model.vlm.backbone.language_model.layers,
            model.vlm.backbone.visual.blocks,
            model.world_model.blocks,
            model.action_head.blocks,
        ]
        blocks = [getattr(m[0], "_checkpoint_wrapped_module", m[0]) for m in lists]
        calls = [0] * len(blocks)

        def count(index: int, calls: list[int] = calls):
            return lambda *_: calls.__setitem__(index, calls[index] + 1)

        for i, block in enumerate(blocks):
            block.register_forward_pre_hook(count(i))  # pre: recomputation may stop early
        torch.manual_seed(1)
        loss, _ = model(batch)
        loss.backward()
        grads = {n.replace("._checkpoint_wrapped_module", ""): p.grad for n, p in model.named_parameters()}
        results[enabled] = (calls, {n: g for n, g in grads.items() if g is not None})
    assert results[False][0] == [1, 1, 1, 1]
    assert results[True][0] == [2, 2, 2, 2]  # recomputed in the backward pass
    assert results[False][1].keys() == results[True][1].keys()
    for name, grad in results[False][1].items():
        torch.testing.assert_close(results[True][1][name], grad, msg=name)


def test_a_config_with_the_retired_gradient_checkpointing_field_still_reads():
    from model.configs import GWMVLAConfig, config_from_dict

    values = dataclasses.asdict(tiny_config())
    assert config_from_dict(GWMVLAConfig, {**values, "gradient_checkpointing": True}) == tiny_config()
    with pytest.raises(ValueError, match="unknown fields"):
        config_from_dict(GWMVLAConfig, {**values, "gradient_checkpointin": True})


def test_bfloat16_parameters_with_float32_losses_and_statistics():
    model = make_model(dtype="bfloat16")
    assert model.vlm.queries.dtype == torch.bfloat16
    assert model.world_model.out.weight.dtype == torch.bfloat16
    assert model.normalizer.action_scale.dtype == torch.float32
    torch.manual_seed(1)
    loss, _ = model(make_batch())
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert torch.isfinite(model.vlm.queries.grad.float()).all()


def test_load_policy_reads_an_exported_policy_dir(tmp_path):
    """The layout train.export writes: model.safetensors + config.json {"model": ...} + stats.json."""
    import json

    from safetensors.torch import save_model

    from model.gwm_vla import load_policy

    model = make_model(conditioning="embodied")
    save_model(model, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({"model": dataclasses.asdict(model.cfg), "step": 3}))
    (tmp_path / "stats.json").write_text(json.dumps(STATS))
    policy = load_policy(tmp_path)
    assert not policy.training and policy.cfg == model.cfg
    observation = {
        k: (v[0].numpy() if isinstance(v, torch.Tensor) else v[0]) for k, v in make_batch(1).items()
    }
    model.eval()
    model.reset(seed=2)
    policy.reset(seed=2)
    np.testing.assert_array_equal(
        policy.predict_action_chunk(observation), model.predict_action_chunk(observation)
    )
    (tmp_path / "stats.json").unlink()
    with pytest.raises(FileNotFoundError, match="stats.json"):
        load_policy(tmp_path)


def test_inference_noise_scale_zero_integrates_from_the_priors_mean():
    cfg = tiny_config()
    cfg.action_head = dataclasses.replace(cfg.action_head, inference_noise_scale=0.0)
    torch.manual_seed(0)
    model = GWMVLA(cfg, STATS).eval()
    velocity = torch.linspace(-1, 1, DA)
    with torch.no_grad():  # v = constant c: from u_0 = 0 * eps the Euler sample is exactly c
        model.action_head.out.weight.zero_()
        model.action_head.out.bias.copy_(velocity)
    observation = {
        k: (v[0].numpy() if isinstance(v, torch.Tensor) else v[0]) for k, v in make_batch(1).items()
    }
    chunks = []
    for seed in (1, 2):
        model.reset(seed=seed)
        chunks.append(model.predict_action_chunk(observation))
    expected = velocity * torch.tensor(STATS["action"]["std"]) + torch.tensor(STATS["action"]["mean"])
    for chunk in chunks:
        np.testing.assert_allclose(chunk, expected.expand(T, DA).numpy(), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="inference_noise_scale"):
        dataclasses.replace(cfg.action_head, inference_noise_scale=1.5)
