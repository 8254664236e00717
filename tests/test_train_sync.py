"""The training step reads nothing from the device between log steps: host syncs of a CPU run counted by
patching every Tensor method that copies a value to the host (item, __float__, __int__, __bool__, __index__,
cpu, tolist, numpy, all, any) and the torch.distributed collectives (a 1-rank gloo group, so the trainer's own
collectives run); each call is charged to the step whose forward ran last. The stand-in model isolates the
trainer; the real tiny GWM-VLA (with a cache: L_wm on) adds the model: none of the project's own code reads a
tensor between log steps, and transformers' Qwen3-VL reads only the host-side tensors the prompt builder made,
listed one by one below (that they never touch a device tensor: test_model_gwm_vla.py runs the step on the meta
device, where such a read raises). On CUDA the same run executes every step under
torch.cuda.set_sync_debug_mode("error") (skipped without a GPU). Also: the deferred reduction logs what a
per-step one logs, and a NaN step is skipped on the device exactly as when the host checks every step."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from train_support import StandIn, SyntheticCache, make_dataset, standin_config

from train.metrics import read_metrics
from train.trainer import NonFiniteLossError, Trainer, run

SYNC_METHODS = (
    "item",
    "__float__",
    "__int__",
    "__bool__",
    "__index__",
    "cpu",
    "tolist",
    "numpy",
    "all",
    "any",
)
COLLECTIVES = (
    "all_reduce",
    "all_gather",
    "all_gather_into_tensor",
    "all_gather_object",
    "broadcast",
    "broadcast_object_list",
    "barrier",
    "reduce",
    "reduce_scatter",
    "reduce_scatter_tensor",
    "gather",
    "scatter",
    "all_to_all",
)
# host-side code whose tensors never live on a GPU (the loader and the sampler build batches on the CPU)
DATA_SIDE = tuple(
    os.sep + os.path.join(*parts) + os.sep for parts in (("pipeline",), ("torch", "utils", "data"))
)
STEPS, LOG_EVERY, ACCUM = 8, 4, 2
REPO_DIR = str(Path(__file__).resolve().parents[1]) + os.sep
# (function, method) of every host read transformers' Qwen3-VL makes in a step of the real tiny model, each of a
# tensor on the host (docs/training.md, "Host syncs"): the vision tower reads image_grid_thw (never moved to the
# device, model/vlm.py) and the CPU index lists it builds from it; get_rope_index / get_vision_position_ids and
# the padding-mask check run on the prompt's host tensors before the copy (LatentActionVLM.host_inputs)
TRANSFORMERS_HOST_READS = {
    ("Qwen3VLVisionModel.fast_pos_embed_interpolate", "tolist"),
    ("Qwen3VLVisionModel.rot_pos_emb", "tolist"),
    ("Qwen3VLVisionAttention.forward", "tolist"),
    ("Qwen3VLModel.get_image_features", "tolist"),
    ("Qwen3VLModel.get_rope_index", "tolist"),
    ("Qwen3VLModel.get_rope_index", "__bool__"),
    ("Qwen3VLModel.get_rope_index", "__index__"),
    ("Qwen3VLModel.get_vision_position_ids", "item"),
    ("_ignore_causal_mask_sdpa", "all"),
    ("_ignore_causal_mask_sdpa", "__bool__"),
}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train_sync"))


class Counted(StandIn):
    """The stand-in model; the test reads `calls` (training forwards) to know which step is running."""


def counted_factory(models: list):
    def factory(cfg, stats):
        models.append(Counted(cfg, stats))
        return models[-1]

    return factory


def from_data_side() -> bool:
    frame = sys._getframe(2)
    while frame is not None:
        if any(part in frame.f_code.co_filename for part in DATA_SIDE):
            return True
        frame = frame.f_back
    return False


@pytest.fixture
def sync_log(monkeypatch, tmp_path):
    """[(step, what)] of every host sync and collective while the fixture is active (1-rank gloo group)."""
    models: list[Counted] = []
    calls: list[tuple[int, str]] = []

    def charge(name: str) -> None:
        if models and not from_data_side():
            calls.append((math.ceil(models[-1].calls / ACCUM), name))

    def patch(owner, name: str) -> None:
        original = getattr(owner, name)

        def counted(*args, **kwargs):
            charge(name)
            return original(*args, **kwargs)

        monkeypatch.setattr(owner, name, counted)

    for name in SYNC_METHODS:
        patch(torch.Tensor, name)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    for name in COLLECTIVES:
        patch(dist, name)
    try:
        yield models, calls
    finally:
        monkeypatch.undo()
        dist.destroy_process_group()


def test_no_host_sync_between_log_steps(ds, tmp_path, sync_log):
    models, calls = sync_log
    args = [f"--steps={STEPS}", f"--log.interval={LOG_EVERY}", f"--optim.grad_accum={ACCUM}"]
    run(standin_config(ds, tmp_path / "run", *args, "--checkpoint.interval=4"), counted_factory(models))
    assert models[-1].calls == STEPS * ACCUM
    sync_steps = {s for s in range(1, STEPS + 1) if s % LOG_EVERY == 0}
    between = sorted({(step, name) for step, name in calls if step not in sync_steps and step > 0})
    assert not between, f"host syncs / collectives between log steps (step, call): {between}"
    at_sync = {step for step, _ in calls}
    assert sync_steps <= at_sync, f"the counter saw nothing at the log steps {sync_steps - at_sync}"


def caller(frame) -> tuple[str, str]:
    """(where, function) of the innermost frame outside torch: where is "project" (this repository), a
    site-packages distribution (e.g. "transformers") or the file."""
    while frame is not None and os.sep + "torch" + os.sep in frame.f_code.co_filename:
        frame = frame.f_back
    if frame is None:
        return "torch", "?"
    name = frame.f_code.co_filename
    if "site-packages" + os.sep in name:
        return name.split("site-packages" + os.sep)[1].split(os.sep)[0], frame.f_code.co_qualname
    return ("project" if name.startswith(REPO_DIR) else name), frame.f_code.co_qualname


def test_the_real_model_step_has_no_project_sync(ds, tmp_path, monkeypatch):
    """The real tiny GWM-VLA with a cache (L_wm on), log every 2 of 4 steps: between log
    steps nothing of the project's code reads a tensor or calls a collective, and transformers' reads are
    exactly TRANSFORMERS_HOST_READS (a new one fails here: check it and list it in docs/training.md)."""
    from pipeline.dataset import ShardedDataset
    from train.trainer import gwm_vla_factory

    steps, log_every = 4, 2
    step = [0]
    calls: list[tuple[int, str, str, str]] = []
    original_step = Trainer.train_step

    def train_step(self):
        step[0] = self.state.step + 1  # the step whose forward runs (and whose sync point follows)
        original_step(self)

    def patch(owner, name: str) -> None:
        original = getattr(owner, name)

        def counted(*args, **kwargs):
            if step[0] and not from_data_side():
                calls.append((step[0], *caller(sys._getframe(1)), name))
            return original(*args, **kwargs)

        monkeypatch.setattr(owner, name, counted)

    monkeypatch.setattr(Trainer, "train_step", train_step)
    cfg = standin_config(
        ds,
        tmp_path / "real",
        f"--steps={steps}",
        f"--log.interval={log_every}",
        "--checkpoint.interval=100",
    )
    cache = SyntheticCache(
        ShardedDataset(ds).lengths, cfg.model.world_model.num_patches, cfg.model.world_model.token_dim
    )
    for name in SYNC_METHODS:
        patch(torch.Tensor, name)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        for name in COLLECTIVES:
            patch(dist, name)
        out = run(cfg, gwm_vla_factory, [cache])
    finally:
        monkeypatch.undo()
        dist.destroy_process_group()
    assert out["step"] == steps
    between = [c for c in calls if c[0] % log_every]
    project = sorted({c for c in between if c[1] != "transformers"})
    assert not project, f"host reads / collectives between log steps (step, where, function, call): {project}"
    assert {(function, method) for _, _, function, method in between} == TRANSFORMERS_HOST_READS
    at_sync = {c[3] for c in calls if c[0] % log_every == 0 and c[1] == "project"}
    assert "all_gather" in at_sync, f"the counter saw no reduction at the log steps: {at_sync}"
    assert [r["step"] for r in read_metrics(tmp_path / "real") if "loss_wm" in r] == [2, 4]


def test_deferred_log_records_equal_per_step_ones(ds, tmp_path):
    """log.interval=3: the records at steps 3 and 6 hold what a log.interval=1 run records there (losses,
    gradient norm, lr), bitwise; the steps in between are not logged."""
    base = ["--steps=6", "--checkpoint.interval=6"]
    run(standin_config(ds, tmp_path / "every", *base), counted_factory([]))
    run(standin_config(ds, tmp_path / "third", *base, "--log.interval=3"), counted_factory([]))
    every = {r["step"]: r for r in read_metrics(tmp_path / "every") if "loss" in r}
    third = {r["step"]: r for r in read_metrics(tmp_path / "third") if "loss" in r}
    assert sorted(third) == [3, 6] and sorted(every) == list(range(1, 7))
    for step, record in third.items():
        for key in ("loss", "loss_action", "grad_norm", "lr"):
            assert record[key] == every[step][key], (step, key)
        assert record["skipped"] == 0 and record["samples_per_s"] > 0 and record["data_wait_max_s"] >= 0


def test_a_nan_step_is_skipped_on_the_device(ds, tmp_path):
    """A NaN at step 2 of 6 with log.interval=3: the weights end bitwise where the per-step check leaves them,
    the skipped step's event names step index 1, the record at step 3 counts it; repeated NaNs abort at the
    next sync point, naming the step where the run of skips reached max_nonfinite_steps."""
    base = ["--steps=6", "--checkpoint.interval=6"]
    every = run(standin_config(ds, tmp_path / "every", *base), lambda c, s: StandIn(c, s, nan_calls=(2,)))
    third = run(
        standin_config(ds, tmp_path / "third", *base, "--log.interval=3"),
        lambda c, s: StandIn(c, s, nan_calls=(2,)),
    )
    assert every["skipped_steps"] == third["skipped_steps"] == 1
    for a, b in zip(every["model"].state_dict().values(), third["model"].state_dict().values(), strict=True):
        assert torch.equal(a, b)
    records = read_metrics(tmp_path / "third")
    assert [r["step"] for r in records if r.get("event") == "skipped"] == [1]
    assert [(r["step"], r["skipped"]) for r in records if "loss" in r] == [(3, 1), (6, 0)]
    with pytest.raises(NonFiniteLossError, match=r"2 consecutive steps .* last at step 2"):
        run(
            standin_config(ds, tmp_path / "abort", *base, "--log.interval=3", "--max_nonfinite_steps=2"),
            lambda c, s: StandIn(c, s, nan_calls=(2, 3)),
        )
    assert not [r for r in read_metrics(tmp_path / "abort") if "loss" in r]  # aborted at its first sync point


class OnDevice(StandIn):
    """The stand-in on a GPU: the batch's tensors go to the model's device asynchronously."""

    def forward(self, batch):
        device = self.action_mean.device
        moved = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
        return super().forward(moved)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none on the CPU CI machine)")
def test_no_cuda_sync_inside_a_step(ds, tmp_path, monkeypatch):
    """Every `Trainer.train_step` of a CUDA run under set_sync_debug_mode("error"): any synchronising CUDA call
    inside a step raises; the reductions at the sync points run outside it."""
    from train.trainer import Trainer

    original = Trainer.train_step

    def strict_step(self):
        torch.cuda.set_sync_debug_mode("error")
        try:
            original(self)
        finally:
            torch.cuda.set_sync_debug_mode("default")

    monkeypatch.setattr(Trainer, "train_step", strict_step)
    args = [f"--steps={STEPS}", f"--log.interval={LOG_EVERY}", f"--optim.grad_accum={ACCUM}", "--device=cuda"]
    out = run(standin_config(ds, tmp_path / "cuda", *args), lambda c, s: OnDevice(c, s))
    assert out["step"] == STEPS
    assert [r["step"] for r in read_metrics(tmp_path / "cuda") if "loss" in r] == [4, 8]
