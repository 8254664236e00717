"""The BatchRing relies on private DataLoader code (pipeline/loader.py, WindowLoader): it overrides
`DataLoader._get_iterator` and expects that method to build the iterator, the workers to start inside
`_MultiProcessingDataLoaderIter.__init__` (so the batch builder's ring reaches them), and `DataLoader.__iter__` to
be `_get_iterator`'s only caller (also for persistent workers). These are the sources the override was written
against (torch 2.11.0); a torch that changes any of them fails here, loudly, before a run could silently fall
back to torch's own hand-off or hang: re-read the three methods, adapt WindowLoader, then update the hashes."""

from __future__ import annotations

import hashlib
import inspect

import torch
from torch.utils.data import dataloader

from pipeline.loader import WindowLoader

WRITTEN_FOR = "2.11.0"
SOURCES = {  # qualified name -> sha256 of inspect.getsource in torch WRITTEN_FOR
    "DataLoader._get_iterator": "32007420e0152b4e4bc12adba0fadec1eca5064fefb89a24fe7b6acfdb334e45",
    "DataLoader.__iter__": "d4b219cd211f60a78b2ba242efefecd09f97456f91cb99539c4d782feed8f74e",
    "_MultiProcessingDataLoaderIter.__init__": "b114ab957dd70dc4dee44f845b6ffd3aeda95558726f6f1dc7f0dec7bbdd50ca",
}


def test_the_private_dataloader_code_the_ring_overrides_is_unchanged():
    changed = []
    for name, expected in SOURCES.items():
        owner, method = name.split(".")
        source = inspect.getsource(getattr(getattr(dataloader, owner), method))
        if hashlib.sha256(source.encode()).hexdigest() != expected:
            changed.append(name)
    assert not changed, (
        f"torch {torch.__version__} changed {changed} (the BatchRing override of DataLoader._get_iterator in "
        f"pipeline/loader.py was written against torch {WRITTEN_FOR}): re-check WindowLoader, then update SOURCES"
    )


def test_the_override_keeps_the_signature_it_replaces():
    ours = inspect.signature(WindowLoader._get_iterator)
    theirs = inspect.signature(dataloader.DataLoader._get_iterator)
    assert list(ours.parameters) == list(theirs.parameters) == ["self"]
    assert (
        WindowLoader.__iter__ is dataloader.DataLoader.__iter__
    )  # torch's __iter__ is what calls the override
