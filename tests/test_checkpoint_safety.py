"""Reading a checkpoint runs no code from it (train/dcp_reader.py, train/checkpoint.py).

A pickle whose `__reduce__` would create a marker file is planted in each kind of file of a real DCP
checkpoint folder (written by the trainer): the `.metadata`, a byte entry and a tensor entry inside the
`.distcp`, `meta.json`, `rng/rank_0.safetensors`. Export, fine-tuning's init_from transfer and resume read
it: where they read the file they refuse it with a CheckpointError naming the file (and the class the
pickle names), exit 2 from the commands; where they do not, they load; the marker never appears. Control:
torch's own reader does run the planted `.metadata` and byte entry (the marker appears), so the payloads
are live.
"""

from __future__ import annotations

import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from _training import train_tiny
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.format_utils import dcp_to_torch_save
from torch.distributed.checkpoint.metadata import BytesStorageMetadata, TensorStorageMetadata
from train_support import make_dataset

from model.configs import GWMVLAConfig
from train import cli as train_cli
from train.checkpoint import Checkpointer, CheckpointError, read_meta, transfer_model_weights
from train.dcp_reader import load_dcp, read_dcp_metadata
from train.export import main as export_main
from train.overrides import from_dict
from train.trainer import gwm_vla_factory

KINDS = ("metadata", "byte_entry", "tensor_entry", "meta_json", "rng")
READS = {  # the files each path reads
    "export": {"metadata", "tensor_entry", "meta_json"},  # model tensors + meta.json, no optimizer
    "init_from": {"metadata", "tensor_entry"},  # model tensors only
    "resume": set(KINDS),
}
CRAFTED_FILE = {
    "metadata": ".metadata",
    "byte_entry": "__0_0.distcp",
    "tensor_entry": "__0_0.distcp",
    "meta_json": "meta.json",
    "rng": "rng/rank_0.safetensors",
}
CLASS = "posix.system"  # what os.system pickles as


class Payload:
    """Unpickled, it runs `touch marker` (what a hostile checkpoint would do with worse commands)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("checkpoint_safety")
    ds = make_dataset(root)
    return ds, train_tiny(ds, root / "run") / "step_00000002"


def _entry(ckpt: Path, kind: str):
    """The storage record of the first optimizer byte entry or of a model tensor."""
    metadata = read_dcp_metadata(ckpt)
    want = BytesStorageMetadata if kind == "byte_entry" else TensorStorageMetadata
    for index, info in metadata.storage_data.items():
        if isinstance(metadata.state_dict_metadata[index.fqn], want) and (
            kind == "byte_entry" or index.fqn.startswith("model.")
        ):
            return index.fqn, info
    raise AssertionError(f"no {kind} in {ckpt}")


def craft(src: Path, dest: Path, kind: str, marker: Path) -> Path:
    """A copy of checkpoint `src` at `dest` with the payload planted in one kind of file."""
    shutil.copytree(src, dest)
    if kind == "metadata":  # the real metadata, with the payload inside one of its records
        metadata = read_dcp_metadata(dest)
        metadata.planner_data["payload"] = Payload(marker)
        (dest / ".metadata").write_bytes(pickle.dumps(metadata))
    elif kind in ("byte_entry", "tensor_entry"):  # a raw pickle over the entry's bytes
        _fqn, info = _entry(dest, kind)
        payload = pickle.dumps(Payload(marker), protocol=5 if kind == "byte_entry" else 2)
        assert len(payload) <= info.length
        with open(dest / info.relative_path, "r+b") as f:
            f.seek(info.offset)
            f.write(payload + b"\0" * (info.length - len(payload)))
    else:
        (dest / CRAFTED_FILE[kind]).write_bytes(pickle.dumps(Payload(marker)))
    return dest


def resume_argv(ds: Path, out: Path, ckpt: Path) -> list[str]:
    return [
        f"--data.roots={ds}",
        f"--out_dir={out}",
        f"--checkpoint.resume={ckpt}",
        "--steps=4",
        "--data.batch_size=2",
        "--log.progress=false",
        "--log.tensorboard=false",
    ]


@pytest.mark.parametrize("path", sorted(READS))
@pytest.mark.parametrize("kind", KINDS)
def test_a_planted_pickle_is_refused_or_never_read(trained, tmp_path, capsys, kind, path):
    ds, source = trained
    marker = tmp_path / "marker"
    ckpt = craft(source, tmp_path / "step_00000002", kind, marker)
    refused = kind in READS[path]
    if path == "export":
        out = tmp_path / "policy"
        rc = export_main([str(ckpt), "--out", str(out)])
        assert rc == (2 if refused else 0)
        assert out.exists() != refused  # nothing written on refusal
        message = capsys.readouterr().err
    elif path == "init_from":
        meta = read_meta(source)
        model = gwm_vla_factory(from_dict(GWMVLAConfig, meta["config"]["model"]), meta["stats"])
        message = ""
        if refused:
            with pytest.raises(CheckpointError) as info:
                transfer_model_weights(ckpt, model)
            message = str(info.value)
        else:
            assert "tensors loaded" in transfer_model_weights(ckpt, model)[0]
    else:
        rc = train_cli.main(resume_argv(ds, tmp_path / "run", ckpt), "debug")
        assert rc == 2  # every kind is read by a resume
        message = capsys.readouterr().err
    assert not marker.exists()
    if refused:
        assert str(ckpt / CRAFTED_FILE[kind]) in message, message
        if kind in ("metadata", "byte_entry", "tensor_entry"):
            assert CLASS in message, message
        if kind in ("byte_entry", "tensor_entry"):
            assert repr(_entry(ckpt, kind)[0]) in message, message  # the entry's key


def test_init_from_through_the_trainer_exits_2(trained, tmp_path, capsys):
    ds, source = trained
    marker = tmp_path / "marker"
    ckpt = craft(source, tmp_path / "step_00000002", "metadata", marker)
    argv = [a for a in resume_argv(ds, tmp_path / "run", ckpt) if not a.startswith("--checkpoint.resume")]
    assert train_cli.main([*argv, "--checkpoint.resume=none", f"--checkpoint.init_from={ckpt}"], "debug") == 2
    err = capsys.readouterr().err
    assert str(ckpt / ".metadata") in err and CLASS in err and not marker.exists()


@pytest.mark.parametrize("kind", ["metadata", "byte_entry"])
def test_torchs_own_reader_runs_the_planted_pickles(trained, tmp_path, kind):
    _, source = trained
    marker = tmp_path / "marker"
    ckpt = craft(source, tmp_path / "step_00000002", kind, marker)
    try:
        dcp_to_torch_save(ckpt, tmp_path / "all.pt")  # DCP's FileSystemReader + DefaultLoadPlanner
    except (Exception, CheckpointException):
        pass  # the payload's return value is no metadata / no torch.save entry; it ran before that
    assert marker.exists()


def test_the_safe_reader_loads_what_torchs_reader_loads(trained, tmp_path):
    """The same tensors and byte entries as DCP's own reader on an untouched checkpoint."""
    _, source = trained
    dcp_to_torch_save(source, tmp_path / "all.pt")  # every key, through DCP's own reader
    reference = torch.load(tmp_path / "all.pt", weights_only=True)
    metadata = read_dcp_metadata(source)
    state = {
        key: torch.empty(tuple(md.size), dtype=md.properties.dtype)
        for key, md in metadata.state_dict_metadata.items()
        if isinstance(md, TensorStorageMetadata)
    }
    state.update({key: None for key, md in metadata.state_dict_metadata.items() if key not in state})
    load_dcp(state, source)
    flat_reference = {}

    def flatten(prefix, value):
        if isinstance(value, dict):
            for k, v in value.items():
                flatten(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, list) and prefix.endswith("param_groups"):
            for i, v in enumerate(value):
                flatten(f"{prefix}.{i}", v)
        else:
            flat_reference[prefix] = value

    flatten("", reference)
    assert set(state) == set(flat_reference)
    for key, value in state.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, flat_reference[key]), key
        else:
            assert value == flat_reference[key], key


def test_a_storage_record_outside_the_folder_is_refused(trained, tmp_path):
    _, source = trained
    ckpt = tmp_path / "step_00000002"
    shutil.copytree(source, ckpt)
    metadata = read_dcp_metadata(ckpt)
    index = next(iter(metadata.storage_data))
    metadata.storage_data[index].relative_path = "../../elsewhere/__0_0.distcp"
    (ckpt / ".metadata").write_bytes(pickle.dumps(metadata))
    with pytest.raises(CheckpointError, match=r"\.\./\.\./elsewhere/__0_0\.distcp") as info:
        read_dcp_metadata(ckpt)
    assert index.fqn in str(info.value)


def test_a_latest_pointer_outside_the_folder_is_refused(tmp_path):
    (tmp_path / "latest").write_text("../other_run/checkpoints/step_00000010\n")
    with pytest.raises(CheckpointError, match="step_NNNNNNNN"):
        Checkpointer(tmp_path).latest()


def test_a_meta_json_without_the_checkpoint_keys_is_refused(trained, tmp_path, capsys):
    _, source = trained
    ckpt = tmp_path / "step_00000002"
    shutil.copytree(source, ckpt)
    (ckpt / "meta.json").write_text('{"step": 2}')
    assert export_main([str(ckpt), "--out", str(tmp_path / "policy")]) == 2
    err = capsys.readouterr().err
    assert str(ckpt / "meta.json") in err and "'config'" in err and not (tmp_path / "policy").exists()
