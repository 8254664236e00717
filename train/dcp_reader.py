"""Reading DCP checkpoints (torch.distributed.checkpoint) without running code from them.

torch's own reader unpickles `.metadata` with `pickle.load`, and its `DefaultLoadPlanner` reads the byte
entries of a `.distcp` file (the optimizer's hyper-parameters) with `torch.load(weights_only=False)`: a
crafted file runs whatever its pickle names. Here
- `.metadata` goes through `MetadataUnpickler`, whose `find_class` admits only what DCP's metadata is made of
  (`METADATA_GLOBALS` and the torch dtypes), and must unpickle to a `Metadata` whose entries all lie in
  `__<rank>_<n>.distcp` files of the checkpoint folder;
- byte entries go through `torch.load(weights_only=True)` (`WeightsOnlyLoadPlanner`), as the tensor entries
  already do in `FileSystemReader.read_data`.
Anything else is a `CheckpointError` naming the file and the class the pickle tried to load.
`load_dcp(state, path)` is the one DCP read of the project (resume, fine-tuning, export).
"""

from __future__ import annotations

import dataclasses
import io
import pickle
import re
from pathlib import Path
from typing import Any

import torch
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint._traverse import set_element
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.default_planner import DefaultLoadPlanner
from torch.distributed.checkpoint.filesystem import _StorageInfo
from torch.distributed.checkpoint.metadata import Metadata, StorageMeta
from torch.distributed.checkpoint.planner import LoadPlan, LoadPlanner, ReadItem
from torch.futures import Future

from pipeline.fsutil import member
from pipeline.schema import FormatError

METADATA_FILE = ".metadata"
DISTCP_NAME = re.compile(r"__\d+_\d+\.distcp")  # the files DCP's FileSystemWriter names

# What a `.metadata` written by torch 2.11's FileSystemWriter refers to (pickletools on the Checkpointer's
# files), besides torch dtypes; each is a plain record or a lookup, none runs code when rebuilt.
METADATA_GLOBALS = frozenset(
    {
        ("torch.distributed.checkpoint.metadata", "Metadata"),
        ("torch.distributed.checkpoint.metadata", "TensorStorageMetadata"),
        ("torch.distributed.checkpoint.metadata", "BytesStorageMetadata"),
        ("torch.distributed.checkpoint.metadata", "ChunkStorageMetadata"),
        ("torch.distributed.checkpoint.metadata", "TensorProperties"),
        ("torch.distributed.checkpoint.metadata", "MetadataIndex"),
        ("torch.distributed.checkpoint.metadata", "StorageMeta"),
        ("torch.distributed.checkpoint.metadata", "_MEM_FORMAT_ENCODING"),  # an Enum
        ("torch.distributed.checkpoint.filesystem", "_StorageInfo"),
        ("torch", "Size"),
        ("torch.serialization", "_get_layout"),  # torch.layout pickles as _get_layout("torch.strided")
        ("pathlib", "PosixPath"),  # StorageMeta.checkpoint_id
    }
)


NOT_DATA = ": a checkpoint entry holds only tensors and plain Python values"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, from another config, or holds more than checkpoint data."""


class MetadataUnpickler(pickle.Unpickler):
    """Unpickles a DCP `.metadata`, refusing every global outside METADATA_GLOBALS and the torch dtypes."""

    def __init__(self, file: io.BufferedIOBase, where: Path) -> None:
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in METADATA_GLOBALS or (
            module == "torch" and isinstance(getattr(torch, name, None), torch.dtype)
        ):
            return super().find_class(module, name)
        raise CheckpointError(
            f"{self.where}: refusing to load {module}.{name}: a DCP metadata file holds only DCP's metadata "
            "records, torch.Size and dtypes (this file was not written by torch.distributed.checkpoint, or "
            "was altered)"
        )


class _Named(Exception):
    """The first global a pickle names (raised by _FirstGlobal)."""


class _FirstGlobal(pickle.Unpickler):
    """Reads a pickle only up to its first global, which it reports instead of importing (no code runs)."""

    def find_class(self, module: str, name: str) -> Any:
        raise _Named(f"{module}.{name}")


def _refusal(error: Exception, data: bytes) -> str:
    """Why torch.load(weights_only=True) refused `data`, naming the class the pickle tried to load."""
    named = re.search(r"GLOBAL ([\w.]+)", str(error))
    if named:
        return f"refusing to load {named.group(1)}{NOT_DATA}"
    if not data.startswith(b"PK"):  # a bare pickle, not torch.save's zip: find what it names
        try:
            _FirstGlobal(io.BytesIO(data)).load()
        except _Named as found:
            return f"refusing to load {found}{NOT_DATA}"
        except Exception:
            pass
    lines = [line for line in str(error).splitlines() if line.strip() and not line.startswith("Check the")]
    return f"not a torch.save entry ({type(error).__name__}: {(lines or [''])[-1][:200]})"


def read_dcp_metadata(path: Path) -> Metadata:
    """The `.metadata` of DCP checkpoint folder `path`, read with MetadataUnpickler and checked."""
    where = Path(path) / METADATA_FILE
    try:
        with open(where, "rb") as f:
            metadata = MetadataUnpickler(f, where).load()
    except CheckpointError:
        raise
    except FileNotFoundError:
        raise CheckpointError(f"{path}: not a DCP checkpoint (no {METADATA_FILE})") from None
    except Exception as e:  # truncated or not a pickle
        raise CheckpointError(f"{where}: not a DCP metadata file ({type(e).__name__}: {e})") from None
    if not isinstance(metadata, Metadata) or not isinstance(metadata.storage_data, dict):
        raise CheckpointError(f"{where}: not a DCP metadata file (holds a {type(metadata).__name__})")
    files: set[str] = set()
    for index, info in metadata.storage_data.items():
        fqn = getattr(index, "fqn", index)
        if not isinstance(info, _StorageInfo) or not all(
            isinstance(v, int) and v >= 0 for v in (info.offset, info.length)
        ):
            raise CheckpointError(f"{where}: entry {fqn!r}: storage record {info!r} is not DCP's")
        if info.relative_path not in files:
            try:
                member(str(path), info.relative_path, DISTCP_NAME, f"{where} entry {fqn!r}")
            except FormatError as e:
                raise CheckpointError(str(e)) from None
            files.add(info.relative_path)
    if metadata.storage_meta is None:  # as FileSystemReader.read_metadata does
        metadata.storage_meta = StorageMeta()
    return metadata


class SafeFileSystemReader(dcp.FileSystemReader):
    """FileSystemReader whose `.metadata` is read by `read_dcp_metadata` (once, before DCP plans: DCP itself
    catches a read_metadata error and looks for per-rank files instead) and whose read errors name the file."""

    def __init__(self, path: Path) -> None:
        super().__init__(str(path))
        self.folder = Path(path)
        self.metadata = read_dcp_metadata(self.folder)

    def read_metadata(self, *args: Any, **kwargs: Any) -> Metadata:
        assert self.metadata.storage_meta is not None  # read_dcp_metadata sets one
        self.metadata.storage_meta.load_id = self.load_id
        return self.metadata

    def read_data(self, plan: LoadPlan, planner: LoadPlanner) -> Future[None]:
        for item in plan.items:  # one at a time, so that an error names its entry
            try:
                super().read_data(dataclasses.replace(plan, items=[item]), planner).wait()
            except CheckpointError:
                raise
            except Exception as e:  # a tensor entry torch.load(weights_only=True) refused, a short file
                info = self.storage_data[item.storage_index]
                data = b""
                if isinstance(e, pickle.UnpicklingError):
                    with open(self.folder / info.relative_path, "rb") as f:
                        f.seek(info.offset)
                        data = f.read(info.length)
                raise CheckpointError(
                    f"{self.folder / info.relative_path}: entry {item.dest_index.fqn!r}: {_refusal(e, data)}"
                ) from None
        done: Future[None] = Future()
        done.set_result(None)
        return done


class WeightsOnlyLoadPlanner(DefaultLoadPlanner):
    """DefaultLoadPlanner whose byte entries are read with torch.load(weights_only=True)."""

    def __init__(self, folder: Path) -> None:
        super().__init__()
        self.folder = Path(folder)

    def load_bytes(self, read_item: ReadItem, value: io.BytesIO) -> None:
        data = value.getvalue()
        try:
            obj = torch.load(io.BytesIO(data), weights_only=True)
        except Exception as e:
            assert self.metadata is not None
            name = self.metadata.storage_data[read_item.storage_index].relative_path
            raise CheckpointError(
                f"{self.folder / name}: entry {read_item.dest_index.fqn!r}: {_refusal(e, data)}"
            ) from None
        fqn = read_item.dest_index.fqn
        if self.flatten_state_dict:  # as DefaultLoadPlanner.load_bytes
            set_element(self.original_state_dict, self.mappings[fqn], obj)
        else:
            self.state_dict[fqn] = obj


def load_dcp(state: dict[str, Any], path: Path) -> None:
    """dcp.load of `state` (in place, resharded to this world size) from checkpoint folder `path`, through
    SafeFileSystemReader and WeightsOnlyLoadPlanner; CheckpointError for a file that is not checkpoint data."""
    reader = SafeFileSystemReader(Path(path))
    try:
        dcp.load(state, storage_reader=reader, planner=WeightsOnlyLoadPlanner(Path(path)))
    except CheckpointException as e:  # DCP wraps each rank's error: ours name the file, DCP's the key
        errors = [error for error, _trace in e.failures.values()]
        ours = [error for error in errors if isinstance(error, CheckpointError)]
        if ours:
            raise CheckpointError(str(ours[0])) from None
        raise CheckpointError(f"{path}: {type(errors[0]).__name__}: {errors[0]}") from e
