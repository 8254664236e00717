"""How `model/gwm_vla.py` joins VLM, world model and action head, tested on the COMPOSED model.

Each test perturbs one known input of a full `GWMVLA.forward` (a cache step, one latent-action group, the
state, a padding flag) or records what the parts received, and compares with what the paper's equations
say by hand:
    p_hat_{t+1} = F(p_{0..t}, r_{0..t}, A_{0..t})       (block-causal over steps, bidirectional within one)
    L_wm = mean_b (1/T_b) sum_{t valid} mean |p_hat_{t+1} - p_{t+1}|,   L = L_action + lambda L_wm
    the head: v(u_gamma, gamma | A_{0..T-1}, s_0) on the NORMALISED action chunk and state.

The mis-wiring each test guards (scripts/mutants.py applies each as a one-line mutation; none may survive):
- test_world_model_inputs_are_p0_to_pT_minus_1_and_targets_p1_to_pT: target p_t instead of p_{t+1};
  p_{t+1} fed as input; latent-action groups reordered before the world model; is_pad ignored.
- test_latent_action_group_t_drives_step_t_and_not_earlier_steps: groups reversed relative to p_t (in the
  composition or inside the world model); a time mask that lets step t see step t+1.
- test_cache_step_t_plus_1_is_a_target_never_an_input_of_step_t: p_{t+1} fed in; target p_t.
- test_tokens_of_one_step_see_each_other_in_the_composed_model: a per-token causal mask.
- test_action_head_reads_every_latent_group_and_the_state: head conditioned on A_0 only; head ignores s_0
  (in training and in predict_action_chunk).
- test_lambda_is_the_papers_value_and_the_configured_one_is_used: lambda changed; lambda hard-coded.
- test_head_trains_on_normalised_actions_and_state: actions or state not normalised in training while
  predict_action_chunk un-normalises.
- test_padded_world_model_steps_do_not_count: wm.is_pad ignored (a padded step scored or its values used).
- test_each_view_reaches_its_own_image_slot: the views reordered (reversed) on their way into the VLM.
- test_state_uses_the_state_statistics_when_the_dims_match: the state normalised with the action statistics
  (state_dim == action_dim, so no shape mismatch gives it away).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_model_gwm_vla import ACTION_MEAN, ACTION_STD, STATE_MEAN, STATE_STD, STATS, make_batch, make_model

from model.configs import GWMVLAConfig, tiny_config
from model.gwm_vla import GWMVLA
from train.recipes import get_recipe

CFG = tiny_config()
T, K, P, D = CFG.horizon, CFG.queries_per_step, CFG.world_model.num_patches, CFG.world_model.token_dim


class Recorder:
    """Forward hooks on the parts of one composed model: the VLM output (optionally shifted by `delta`),
    the world model's inputs and output, and the arguments the action head's loss received."""

    def __init__(self, model) -> None:
        self.delta: torch.Tensor | None = None
        self.seen: dict = {}
        model.vlm.register_forward_hook(self._vlm)
        model.world_model.register_forward_hook(self._wm)
        original = model.action_head.loss

        def head_loss(actions, is_pad, cond, state, *args, **kwargs):
            self.seen["head"] = (actions.detach().clone(), cond.detach().clone(), state.detach().clone())
            return original(actions, is_pad, cond, state, *args, **kwargs)

        model.action_head.loss = head_loss  # instance attribute shadows the method

    def _vlm(self, _module, _args, out):
        self.seen["hidden"] = out.detach().clone()
        return out if self.delta is None else out + self.delta

    def _wm(self, _module, args, out):
        self.seen["wm_in"] = [a.detach().clone() for a in args]
        self.seen["wm_out"] = out.detach().clone()


def forward(model, batch, seed: int = 7):
    """One training forward with a fixed draw of the head's noise and gamma."""
    torch.manual_seed(seed)
    with torch.no_grad():
        return model(batch)


def group_delta(batch_size: int, hidden: int, group: int, scale: float = 3.0) -> torch.Tensor:
    """A shift of the VLM output on the K queries of latent-action group `group` only: [B, Q, H]."""
    num_queries = T * K
    delta = torch.zeros(batch_size, num_queries, hidden)
    delta[:, group * K : (group + 1) * K] = scale * torch.randn(
        batch_size, K, hidden, generator=torch.Generator().manual_seed(group)
    )
    return delta


def hand_l_wm(pred: torch.Tensor, patches: torch.Tensor, is_pad: torch.Tensor) -> float:
    """The paper's L_wm with the documented reduction, written out with loops (no library helper)."""
    per_sample = []
    for b in range(pred.shape[0]):
        errors = [
            (pred[b, t] - patches[b, t + 1]).abs().mean().item()
            for t in range(pred.shape[1])
            if not (is_pad[b, t] or is_pad[b, t + 1])
        ]
        if errors:
            per_sample.append(sum(errors) / len(errors))
    return sum(per_sample) / len(per_sample)


def test_world_model_inputs_are_p0_to_pT_minus_1_and_targets_p1_to_pT():
    model = make_model(wm_loss_weight=0.25)
    rec = Recorder(model)
    batch = make_batch(batch=3, seed=4)
    batch["wm.is_pad"][1, T] = True  # sample 1's last cache step is padding
    _, metrics = forward(model, batch)
    actions, registers, patches = rec.seen["wm_in"]
    torch.testing.assert_close(patches, batch["wm.patch_tokens"][:, :T])  # p_0 .. p_{T-1}
    torch.testing.assert_close(registers, batch["wm.register_tokens"])  # r_0 .. r_{T-1}
    hidden = rec.seen["hidden"]  # [B, Q, H]: group t = queries t*K .. t*K + K - 1, in order
    for t in range(T):
        torch.testing.assert_close(actions[:, t], hidden[:, t * K : (t + 1) * K])
    expected = hand_l_wm(rec.seen["wm_out"], batch["wm.patch_tokens"], batch["wm.is_pad"])
    assert metrics["loss_wm"].item() == pytest.approx(expected, rel=1e-5)


def test_latent_action_group_t_drives_step_t_and_not_earlier_steps():
    model = make_model()
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=5)
    forward(model, batch)
    base = rec.seen["wm_out"]
    hidden = rec.seen["hidden"].shape[-1]
    for group in (0, T - 1, 1):
        rec.delta = group_delta(2, hidden, group)
        forward(model, batch)
        moved = (rec.seen["wm_out"] - base).abs().amax(dim=(0, 2, 3))  # [T]: change of p_hat_{t+1} per step t
        assert moved[group] > 1e-4, (group, moved)  # A_t is an input of step t
        assert torch.all(moved[:group] == 0), (group, moved)  # and of no earlier step
    rec.delta = None


def test_cache_step_t_plus_1_is_a_target_never_an_input_of_step_t():
    model = make_model()
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=6)
    _, base_metrics = forward(model, batch)
    base = rec.seen["wm_out"]
    for step in range(1, T + 1):  # change p_step only
        changed = {**batch, "wm.patch_tokens": batch["wm.patch_tokens"].clone()}
        changed["wm.patch_tokens"][:, step] += 5.0
        _, metrics = forward(model, changed)
        moved = (rec.seen["wm_out"] - base).abs().amax(dim=(0, 2, 3))  # [T]
        assert torch.all(moved[:step] == 0), (step, moved)  # p_hat_{t+1} for t < step never sees p_step
        if step < T:
            assert moved[step] > 1e-4, (step, moved)  # p_step is the input of step `step`
        else:  # p_T is only a target: predictions unchanged, the loss is not
            assert metrics["loss_wm"].item() != pytest.approx(base_metrics["loss_wm"].item(), rel=1e-4)
    changed = {**batch, "wm.patch_tokens": batch["wm.patch_tokens"].clone()}
    changed["wm.patch_tokens"][:, 0] += 5.0  # p_0 is an input of step 0
    forward(model, changed)
    assert (rec.seen["wm_out"][:, 0] - base[:, 0]).abs().max() > 1e-4


def test_tokens_of_one_step_see_each_other_in_the_composed_model():
    """The first patch position of step 0 reads the LAST patch of step 0 (a per-token causal mask would not)."""
    model = make_model()
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=8)
    forward(model, batch)
    base = rec.seen["wm_out"]
    changed = {**batch, "wm.patch_tokens": batch["wm.patch_tokens"].clone()}
    changed["wm.patch_tokens"][:, 0, P - 1] += 5.0
    forward(model, changed)
    assert (rec.seen["wm_out"][:, 0, 0] - base[:, 0, 0]).abs().max() > 1e-4
    changed = {**batch, "wm.register_tokens": batch["wm.register_tokens"].clone()}
    changed["wm.register_tokens"][:, 0, -1] += 5.0  # the last register token also reaches patch 0
    forward(model, changed)
    assert (rec.seen["wm_out"][:, 0, 0] - base[:, 0, 0]).abs().max() > 1e-4


def test_action_head_reads_every_latent_group_and_the_state():
    model = make_model(wm_loss_weight=0.0)
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=9)
    _, base = forward(model, batch)
    hidden = rec.seen["hidden"].shape[-1]
    for group in range(T):
        rec.delta = group_delta(2, hidden, group)
        _, metrics = forward(model, batch)
        assert metrics["loss_action"].item() != pytest.approx(base["loss_action"].item(), rel=1e-5), group
    rec.delta = None
    shifted = {**batch, "observation.state": batch["observation.state"] + torch.tensor(STATE_STD) * 2.0}
    _, metrics = forward(model, shifted)
    assert metrics["loss_action"].item() != pytest.approx(base["loss_action"].item(), rel=1e-5)
    # deployment: the same observation with another state gives another chunk (same sampling noise)
    model.eval()
    one = {k: (v[0].numpy() if isinstance(v, torch.Tensor) else v[0]) for k, v in batch.items()}
    other = {**one, "observation.state": one["observation.state"] + STATE_STD * 2.0}
    model.reset(seed=3)
    chunk = model.predict_action_chunk(one)
    model.reset(seed=3)
    assert np.abs(model.predict_action_chunk(other) - chunk).max() > 1e-4


def test_lambda_is_the_papers_value_and_the_configured_one_is_used():
    assert GWMVLAConfig().wm_loss_weight == 0.1  # the paper's lambda
    assert get_recipe("main_job").model.wm_loss_weight == 0.1
    assert get_recipe("paper_pretrain_droid").model.wm_loss_weight == 0.1
    batch = make_batch(batch=2, seed=10)
    grads = {}
    for lam in (0.25, 0.5):
        model = make_model(wm_loss_weight=lam)
        torch.manual_seed(7)
        loss, metrics = model(batch)
        assert loss.item() == pytest.approx(
            metrics["loss_action"].item() + lam * metrics["loss_wm"].item(), rel=1e-6
        )
        loss.backward()
        grads[lam] = model.world_model.out.weight.grad.clone()  # only L_wm reaches the world model
    torch.testing.assert_close(grads[0.5], 2.0 * grads[0.25], rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_head_trains_on_normalised_actions_and_state(mode):
    model = make_model(normalization=mode)
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=11)
    forward(model, batch)
    actions, _cond, state = rec.seen["head"]
    raw_a, raw_s = batch["action"].double(), batch["observation.state"].double()
    if mode == "mean_std":
        want_a = (raw_a - torch.tensor(ACTION_MEAN)) / torch.tensor(ACTION_STD)
        want_s = (raw_s - torch.tensor(STATE_MEAN)) / torch.tensor(STATE_STD)
    else:
        qa = [torch.tensor(STATS["action"][q]) for q in ("q01", "q99")]
        qs = [torch.tensor(STATS["observation.state"][q]) for q in ("q01", "q99")]
        want_a = 2 * (raw_a - qa[0]) / (qa[1] - qa[0]) - 1
        want_s = 2 * (raw_s - qs[0]) / (qs[1] - qs[0]) - 1
    torch.testing.assert_close(actions, want_a.float(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(state, want_s.float(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("views", [None, ("wrist", "agentview")])
def test_each_view_reaches_its_own_image_slot(views):
    """The VLM's image slot i of every sample holds view i of the configured order (None: the view names
    sorted): each (sample, view) gets a uniform image of its own brightness v, which the image processor
    turns into pixels mean_c((v / 255 - image_mean_c) / image_std_c) in that slot's rows of pixel_values."""
    model = make_model(views=views)
    batch = make_batch(batch=2, seed=3)
    level = {
        (b, name): 20 + 100 * v + 40 * b for b in range(2) for v, name in enumerate(["agentview", "wrist"])
    }
    for (b, name), value in level.items():
        batch[f"observation.images.{name}"][b] = value
    inputs = model.processor.vlm_inputs(batch)
    order = list(views) if views else ["agentview", "wrist"]
    processor = model.processor.builder.image_processor
    mean, std = torch.tensor(processor.image_mean), torch.tensor(processor.image_std)
    slots = torch.split(
        inputs.pixel_values, inputs.image_grid_thw.prod(-1).tolist()
    )  # sample-major, then view
    assert len(slots) == 4
    for slot, (b, name) in zip(slots, [(b, name) for b in range(2) for name in order], strict=True):
        want = ((level[b, name] / 255 - mean) / std).mean().item()
        assert slot.mean().item() == pytest.approx(want, abs=1e-5), (b, name)
        assert (slot.max() - slot.min()).item() < 1e-5  # uniform: one view's pixels only


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_state_uses_the_state_statistics_when_the_dims_match(mode):
    """state_dim == action_dim: normalising the state with the action statistics would not fail on a shape;
    the state must follow its own statistics, the actions theirs."""
    dim = CFG.action_dim
    state_mean, state_std = np.linspace(5, 9, dim), np.linspace(3, 6, dim)  # far from the action statistics
    stats = {
        "observation.state": {
            "mean": state_mean.tolist(),
            "std": state_std.tolist(),
            "q01": (state_mean - 4).tolist(),
            "q99": (state_mean + 1).tolist(),
        },
        "action": STATS["action"],
    }
    torch.manual_seed(0)
    model = GWMVLA(dataclasses.replace(CFG, state_dim=dim, normalization=mode), stats)
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=13)
    batch["observation.state"] = torch.randn(2, dim, dtype=torch.float64) * 4 + 7
    forward(model, batch)
    actions, _cond, state = rec.seen["head"]
    raw_a, raw_s = batch["action"].double(), batch["observation.state"]
    if mode == "mean_std":
        want_a = (raw_a - torch.tensor(ACTION_MEAN)) / torch.tensor(ACTION_STD)
        want_s = (raw_s - torch.tensor(state_mean)) / torch.tensor(state_std)
    else:
        qa = [torch.tensor(STATS["action"][q]) for q in ("q01", "q99")]
        qs = [torch.tensor(stats["observation.state"][q]) for q in ("q01", "q99")]
        want_a = 2 * (raw_a - qa[0]) / (qa[1] - qa[0]) - 1
        want_s = 2 * (raw_s - qs[0]) / (qs[1] - qs[0]) - 1
    torch.testing.assert_close(state, want_s.float(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(actions, want_a.float(), rtol=1e-5, atol=1e-5)


def test_padded_world_model_steps_do_not_count():
    model = make_model()
    rec = Recorder(model)
    batch = make_batch(batch=2, seed=12)
    batch["wm.is_pad"][0, T - 1 :] = True  # sample 0: p_{T-1}, p_T are padding -> steps T-2, T-1 invalid
    _, metrics = forward(model, batch)
    expected = hand_l_wm(rec.seen["wm_out"], batch["wm.patch_tokens"], batch["wm.is_pad"])
    assert metrics["loss_wm"].item() == pytest.approx(expected, rel=1e-5)
    garbage = {**batch, "wm.patch_tokens": batch["wm.patch_tokens"].clone()}
    garbage["wm.patch_tokens"][0, T] = 1e3  # a padded target's content must not matter
    _, metrics_garbage = forward(model, garbage)
    assert metrics_garbage["loss_wm"].item() == pytest.approx(metrics["loss_wm"].item(), rel=1e-6)
    # a sample whose every step is padded contributes nothing: L_wm is then sample 1's mean alone
    batch["wm.is_pad"][0, :] = True
    _, metrics = forward(model, batch)
    pred, patches = rec.seen["wm_out"], batch["wm.patch_tokens"]
    alone = sum((pred[1, t] - patches[1, t + 1]).abs().mean().item() for t in range(T)) / T
    assert metrics["loss_wm"].item() == pytest.approx(alone, rel=1e-5)
