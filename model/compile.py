"""torch.compile of a model's transformer blocks, in place, from outside the model code (torchtitan's per-block
compile): the wrapper that train/distributed.py applies for `parallel.compile*` and `pipeline cache-vggt
--compile` applies to the VGGT-Omega aggregator.

Blocks are the children of every `nn.ModuleList` whose name ends in `blocks` or `layers` (Qwen3-VL decoder and
ViT, world model, action head, the aggregator's frame / inter-frame blocks and its DINOv3 backbone). Each block
is compiled on its own (`nn.Module.compile`: parameter and state-dict names stay as they are), so FSDP2 can
shard block by block around them; blocks of one class share their compiled graphs.
"""

from __future__ import annotations

from torch import nn

BLOCK_LIST_SUFFIXES = ("blocks", "layers")
COMPILE_BACKENDS = ("inductor", "aot_eager", "eager")  # torch.compile backends the options accept


def block_lists(model: nn.Module) -> list[tuple[str, nn.ModuleList]]:
    """(name, ModuleList) of every list of transformer blocks in the model."""
    return [
        (name, m)
        for name, m in model.named_modules()
        if isinstance(m, nn.ModuleList) and name.rsplit(".", 1)[-1].endswith(BLOCK_LIST_SUFFIXES)
    ]


def compile_blocks(model: nn.Module, backend: str = "inductor", under: tuple[str, ...] = ()) -> int:
    """torch.compile every block of `model` in place (only the block lists inside the submodules named in
    `under`, e.g. ("world_model",), when given); returns how many blocks were compiled.

    `backend`: "inductor" (generated kernels: the one that pays), "aot_eager" (graph capture + AOTAutograd,
    the ops run eagerly: what CPU tests use, inductor's C++ build takes minutes on a small CPU machine) or
    "eager" (graph capture only)."""
    if backend not in COMPILE_BACKENDS:
        raise ValueError(f"compile backend {backend!r}; expected one of {COMPILE_BACKENDS}")
    count = 0
    for name, blocks in block_lists(model):
        if under and not any(name == u or name.startswith(f"{u}.") for u in under):
            continue
        for block in blocks:
            block.compile(backend=backend)
            count += 1
    return count
