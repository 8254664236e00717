"""Sharded checkpoints with torch.distributed.checkpoint (DCP).

Layout of <out_dir>/checkpoints/:
    step_00000010/         DCP files of {"model", "optim"} (any world size can load them: resharding)
        meta.json          step, scheduler, sampler state, config, counters (rank 0)
        rng/rank_<r>.safetensors   per-rank torch/numpy/python RNG states
    latest                 text file naming the newest complete checkpoint (replaced atomically)
A checkpoint is written to `step_X.tmp/` and renamed once every rank's files are complete, so an
interrupted save never becomes `latest`. keep-last-k deletes older complete checkpoints.
Every read runs no code from the files: DCP data through train.dcp_reader (allow-list unpickler for
`.metadata`, weights_only for the entries), meta.json as JSON, RNG states as safetensors; a file that is not
what this module writes is a CheckpointError naming it.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from safetensors.torch import load_file, save_file
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from model.policy_dir import WEIGHTS, is_policy_dir
from pipeline.fsutil import LOCK_FILE, OutputLock, OutputLockError
from train.dcp_reader import METADATA_FILE, CheckpointError, load_dcp, read_dcp_metadata

LATEST = "latest"
META = "meta.json"
STEP_NAME = re.compile(r"step_\d{8,}")  # step_name()


RunLockError = OutputLockError  # another process is writing the same run directory


class RunLock(OutputLock):
    """The training run's exclusive lock on <out_dir>/.lock (the file stays in out_dir)."""

    def __init__(self, out_dir: Path) -> None:
        super().__init__(Path(out_dir) / LOCK_FILE, str(out_dir), "choose another --out_dir")


def step_name(step: int) -> str:
    return f"step_{step:08d}"


def rng_state() -> dict[str, torch.Tensor]:
    """torch CPU (+ CUDA) / numpy / python RNG states as tensors."""
    out = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state()
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    out["numpy"] = torch.from_numpy(
        np.concatenate([keys.astype(np.int64), [pos, has_gauss]]).astype(np.int64)
    )
    out["numpy_gauss"] = torch.tensor([gauss], dtype=torch.float64)
    _, state, gauss_py = random.getstate()
    out["python"] = torch.tensor(list(state), dtype=torch.int64)
    out["python_gauss"] = torch.tensor([float("nan") if gauss_py is None else gauss_py], dtype=torch.float64)
    return out


def set_rng_state(s: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(s["torch"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state(s["cuda"])
    arr = s["numpy"].numpy()
    np.random.set_state(
        ("MT19937", arr[:624].astype(np.uint32), int(arr[624]), int(arr[625]), float(s["numpy_gauss"][0]))
    )
    gauss = float(s["python_gauss"][0])
    random.setstate((3, tuple(int(v) for v in s["python"].tolist()), None if np.isnan(gauss) else gauss))


def _rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def _barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


class Checkpointer:
    """Save/load of training state under `root`; `async_save` overlaps writing with training."""

    def __init__(self, root: str | Path, keep_last: int = 3, async_save: bool = False):
        self.root = Path(root)
        self.keep_last = keep_last
        self.async_save = async_save
        self._pending: tuple[Any, Path, Path] | None = None  # (future, tmp dir, final dir)
        self._pg = None
        if async_save and dist.is_initialized():
            self._pg = dist.new_group(backend="gloo")  # background collectives off the training group

    # ---- save ----
    def save(self, step: int, model, optimizer, meta: dict[str, Any]) -> Path:
        """Write step `step`; returns the final directory (complete once `wait()` returns for async saves)."""
        self.wait()
        final = self.root / step_name(step)
        tmp = final.with_name(final.name + ".tmp")
        if _rank() == 0:
            shutil.rmtree(tmp, ignore_errors=True)
            (tmp / "rng").mkdir(parents=True)
        _barrier()
        save_file(rng_state(), str(tmp / "rng" / f"rank_{_rank()}.safetensors"))
        if _rank() == 0:
            (tmp / META).write_text(json.dumps({**meta, "step": step}, indent=1, sort_keys=True))
        state = {"model": get_model_state_dict(model), "optim": get_optimizer_state_dict(model, optimizer)}
        if self.async_save:
            future = dcp.async_save(state, checkpoint_id=str(tmp), process_group=self._pg)
            self._pending = (future, tmp, final)
        else:
            dcp.save(state, checkpoint_id=str(tmp))
            self._finalize(tmp, final)
        return final

    def wait(self) -> None:
        """Block until a pending async save is complete and published."""
        if self._pending is None:
            return
        future, tmp, final = self._pending
        self._pending = None
        future.result()
        self._finalize(tmp, final)

    def _finalize(self, tmp: Path, final: Path) -> None:
        _barrier()  # every rank's shard and RNG file is on disk
        if _rank() == 0:
            shutil.rmtree(final, ignore_errors=True)
            os.replace(tmp, final)
            pointer = self.root / (LATEST + ".tmp")
            pointer.write_text(final.name + "\n")
            os.replace(pointer, self.root / LATEST)
            self._prune()
        _barrier()

    def _prune(self) -> None:
        if self.keep_last <= 0:
            return
        done = sorted(p for p in self.root.glob("step_*") if p.is_dir() and not p.name.endswith(".tmp"))
        for old in done[: -self.keep_last]:
            shutil.rmtree(old, ignore_errors=True)

    # ---- load ----
    def latest(self) -> Path | None:
        pointer = self.root / LATEST
        if not pointer.exists():
            return None
        name = pointer.read_text(errors="replace").strip()
        if not STEP_NAME.fullmatch(name):
            raise CheckpointError(f"{pointer}: names {name[:80]!r}, not a step_NNNNNNNN of this folder")
        path = self.root / name
        if not (path / META).exists():
            raise CheckpointError(f"{pointer} names {path.name}, which is missing or incomplete")
        return path


POLICY_META_KEYS = ("step", "config", "stats")
"""What a policy checkpoint's meta.json must hold (the export needs the dataset statistics)."""
ENCODER_META_KEYS = ("step", "config")
"""An encoder pretraining checkpoint's (train/encoder_trainer.py: no action/state statistics)."""


def read_meta(path: Path, required: tuple[str, ...] = POLICY_META_KEYS) -> dict[str, Any]:
    """meta.json of the checkpoint folder `path`, checked to hold the `required` keys and `config.model`."""
    meta_path = Path(path) / META
    if not meta_path.exists():
        raise CheckpointError(f"{path}: not a training checkpoint (no {META})")
    try:
        meta = json.loads(meta_path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{meta_path}: not a JSON file ({e})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
    missing = [key for key in required if key not in meta]
    if missing or not isinstance(meta["config"], dict) or "model" not in meta["config"]:
        raise CheckpointError(
            f"{meta_path}: not a training checkpoint's meta.json (no {missing or 'config.model'})"
        )
    return meta


def _load_safetensors(file: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(file))
    except Exception as e:  # safetensors' own error type for anything that is not a safetensors file
        raise CheckpointError(f"{file}: not a safetensors file ({type(e).__name__}: {e})") from None


def _read_rng_file(rng_file: Path) -> dict[str, torch.Tensor]:
    state = _load_safetensors(rng_file)
    missing = sorted({"torch", "numpy", "numpy_gauss", "python", "python_gauss"} - set(state))
    if missing:
        raise CheckpointError(f"{rng_file}: RNG state lacks {missing} (has {sorted(state)})")
    return state


def load_training_state(
    path: Path, model, optimizer, required: tuple[str, ...] = POLICY_META_KEYS
) -> dict[str, Any]:
    """Load model + optimizer (resharded to this world size) and this rank's RNG; returns meta.json (checked
    to hold `required`)."""
    meta = read_meta(path, required)
    rng_file = Path(path) / "rng" / f"rank_{_rank()}.safetensors"
    rng = _read_rng_file(rng_file) if rng_file.exists() else None  # checked before any state changes
    state = {"model": get_model_state_dict(model), "optim": get_optimizer_state_dict(model, optimizer)}
    load_dcp(state, Path(path))
    set_model_state_dict(model, state["model"])
    set_optimizer_state_dict(model, optimizer, state["optim"])
    if rng is not None:
        set_rng_state(rng)
        meta["rng_restored"] = True
    else:  # a rank that did not exist in the saved run (world size grew): the caller reseeds
        meta["rng_restored"] = False
    return meta


def load_model_weights(path: Path, model) -> None:
    """Model weights only (fine-tuning start) from a training checkpoint dir or an exported policy dir."""
    path = Path(path)
    if is_policy_dir(path):
        from safetensors.torch import load_model

        try:
            load_model(model, str(path / WEIGHTS), strict=True)
        except Exception as e:  # not a safetensors file, or another model's weights
            raise CheckpointError(f"{path / WEIGHTS}: cannot load ({type(e).__name__}: {e})") from None
        return
    if not (path / METADATA_FILE).is_file():
        raise CheckpointError(f"{path}: neither a DCP checkpoint ({METADATA_FILE}) nor an export ({WEIGHTS})")
    state = {"model": get_model_state_dict(model)}
    load_dcp(state, path)
    set_model_state_dict(model, state["model"], options=StateDictOptions(strict=True))


# Fine-tuning (`--checkpoint.init_from`) between embodiments: tensors whose shape depends on the robot's
# state/action sizes or on the cache's patch count start fresh when the shapes differ; the normaliser never
# transfers (the fine-tune dataset's statistics win). Everything else (VLM, queries, world model, head
# trunk) must match exactly.
REINIT_WHEN_SHAPE_DIFFERS = (
    "action_head.state_proj.",  # [w, Ds]
    "action_head.action_in.",  # [w, Da]
    "action_head.out.",  # [Da, w]
    "world_model.within_step_pos",  # [K + 17 + P, d]: P = patches of the cache
)
NEVER_TRANSFERRED = ("normalizer.",)


def read_model_tensors(path: Path) -> dict[str, torch.Tensor]:
    """The model tensors of an exported policy dir (safetensors) or a DCP training checkpoint, at the shapes
    they were saved with (no model needed)."""
    path = Path(path)
    if is_policy_dir(path):
        return _load_safetensors(path / WEIGHTS)
    if not (path / METADATA_FILE).is_file():
        raise CheckpointError(f"{path}: neither a DCP checkpoint ({METADATA_FILE}) nor an export ({WEIGHTS})")
    from torch.distributed.checkpoint.metadata import TensorStorageMetadata

    metadata = read_dcp_metadata(path)
    model = {
        key[len("model.") :]: torch.empty(tuple(md.size), dtype=md.properties.dtype)
        for key, md in metadata.state_dict_metadata.items()
        if key.startswith("model.") and isinstance(md, TensorStorageMetadata)
    }
    if not model:
        raise CheckpointError(f"{path}: the DCP checkpoint has no model tensors")
    state = {"model": model}
    load_dcp(state, path)
    return state["model"]


def transfer_model_weights(path: Path, model) -> list[str]:
    """Initialise `model` from another run's weights (fine-tuning); returns log lines naming every tensor
    that was NOT taken from the checkpoint and why. Raises CheckpointError on any other difference."""
    path = Path(path)
    source = read_model_tensors(path)
    target = model.state_dict()
    keep = [k for k in target if k.startswith(NEVER_TRANSFERRED)]
    missing = sorted(k for k in target if k not in source and k not in keep)
    unexpected = sorted(k for k in source if k not in target and not k.startswith(NEVER_TRANSFERRED))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: not this model's weights: missing {missing[:5]}, unexpected {unexpected[:5]}"
            f" ({len(missing)} missing, {len(unexpected)} unexpected)"
        )
    load, fresh = {}, []
    for key, tensor in target.items():
        if key in keep:
            continue
        saved = source[key]
        if saved.shape == tensor.shape:
            load[key] = saved
        elif key.startswith(REINIT_WHEN_SHAPE_DIFFERS):
            fresh.append(f"{key} {tuple(saved.shape)} -> {tuple(tensor.shape)}")
        else:
            raise CheckpointError(
                f"{path}: {key} has shape {tuple(saved.shape)} in the checkpoint and {tuple(tensor.shape)} in this "
                f"model; only {', '.join(REINIT_WHEN_SHAPE_DIFFERS)} may differ (they are re-initialised)"
            )
    result = model.load_state_dict(load, strict=False)
    assert not result.unexpected_keys, result.unexpected_keys
    notes = [f"init_from {path}: {len(load)} of {len(target)} tensors loaded"]
    if fresh:
        notes.append("re-initialised (shape differs from the checkpoint): " + "; ".join(fresh))
    if keep:
        notes.append(f"kept from this run's dataset statistics (never transferred): {', '.join(keep)}")
    return notes
