"""Typed training configs and the named recipes (code, not YAML): debug, main_job, paper_pretrain_droid,
paper_finetune_libero, ablation_spatial. Select one with `--config <name>`, change fields with
`--section.field=value` (train.overrides)."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.contract import DTYPES
from model.compile import COMPILE_BACKENDS
from model.configs import (
    ActionHeadConfig,
    GWMVLAConfig,
    VLMConfig,
    WorldModelConfig,
    paper_config,
    tiny_config,
)

PARALLEL_MODES = ("ddp", "fsdp")


@dataclass
class DataConfig:
    """Dataset directories (a weighted mixture when several), their VGGT caches and the loader."""

    roots: tuple[str, ...] = ()  # dataset directories (`pipeline ingest` outputs), local paths or fsspec URLs
    weights: tuple[float, ...] = ()  # sampling weight per root; empty = proportional to window counts
    caches: tuple[str, ...] = ()  # VGGT cache dir per root (caches/<cache-id>/); empty = world-model loss off
    # with model.target_view="mixed": the third-person cache per root (data.caches then holds the wrist ones)
    third_person_caches: tuple[str, ...] = ()
    require_cache: bool = False  # refuse to start without caches (paper recipes: L_wm must be on)
    batch_size: int = 4  # per-rank micro-batch (global = batch_size * world_size * grad_accum)
    num_workers: int = 0  # DataLoader worker processes per rank
    prefetch_factor: int = 2  # batches prefetched per worker (num_workers > 0) = its shared batch slots
    decode_threads: int = 1  # JPEG-decoding threads per loader process (pays on many-core nodes)
    decode_device: str = "cpu"  # "cuda": decode JPEGs on the GPU (nvJPEG via torchvision; num_workers 0)
    seed: int = 0  # data-order seed: the order is a function of (seed, epoch) only

    def __post_init__(self) -> None:
        if self.weights and len(self.weights) != len(self.roots):
            raise ValueError(f"data.weights has {len(self.weights)} entries for {len(self.roots)} data.roots")
        if any(w <= 0 for w in self.weights):
            raise ValueError(f"data.weights={self.weights} must all be > 0")
        if self.caches and len(self.caches) != len(self.roots):
            raise ValueError(f"data.caches has {len(self.caches)} entries for {len(self.roots)} data.roots")
        if self.third_person_caches and len(self.third_person_caches) != len(self.caches):
            raise ValueError(
                f"data.third_person_caches has {len(self.third_person_caches)} entries for "
                f"{len(self.caches)} data.caches (one per root)"
            )
        if self.decode_threads < 1:
            raise ValueError(f"data.decode_threads={self.decode_threads} must be >= 1")
        if self.decode_device != "cpu" and self.num_workers > 0:
            raise ValueError(
                f"data.decode_device={self.decode_device!r} decodes in the main process: set data.num_workers=0"
            )
        if self.batch_size < 1 or self.num_workers < 0:
            raise ValueError(
                f"data.batch_size={self.batch_size} must be >= 1, num_workers={self.num_workers} >= 0"
            )


@dataclass
class OptimConfig:
    """AdamW with one learning rate per module, linear warm-up then cosine decay to a floor."""

    lr_vlm: float = 1e-5  # VLM backbone and latent-action queries (`vlm.*`)
    lr_world_model: float = 1e-4  # latent world model (`world_model.*`)
    lr_action_head: float = 1e-4  # flow-matching head (`action_head.*`)
    lr_other: float = 1e-4  # any other parameter
    weight_decay: float = 0.01  # decoupled weight decay on matrices (not on biases, norms, 1-d params)
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    eps: float = 1e-8  # AdamW epsilon
    warmup_steps: int = 100  # linear warm-up from 0
    min_lr_ratio: float = 0.1  # cosine floor as a fraction of each group's peak LR
    grad_clip: float = 1.0  # max global gradient norm; 0 = no clipping
    grad_accum: int = 1  # micro-batches per optimizer step

    def __post_init__(self) -> None:
        if self.grad_accum < 1 or self.warmup_steps < 0:
            raise ValueError(f"optim.grad_accum={self.grad_accum} must be >= 1, warmup_steps >= 0")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"optim.min_lr_ratio={self.min_lr_ratio} not in [0, 1]")


@dataclass
class ParallelConfig:
    """How train/ wraps the single-device model (order: activation checkpointing -> compile -> FSDP/DDP)."""

    mode: str = "ddp"  # "ddp" or "fsdp" (FSDP2 fully_shard per block); ignored in a single process
    param_dtype: str = "float32"  # FSDP2 MixedPrecisionPolicy compute dtype of parameters
    reduce_dtype: str = "float32"  # FSDP2 gradient reduce dtype
    activation_checkpointing: bool = False  # recompute block activations in backward
    compile: bool = False  # torch.compile every block (VLM, world model, action head)
    # the two below are off in every recipe: on a CPU the compile costs more than it saves, and whether it pays on
    # a GPU is what benchmarks/device_suite.py measures (eager vs compiled); `compile` includes both
    compile_world_model: bool = False  # torch.compile the world model's blocks
    compile_action_head: bool = False  # torch.compile the action head's blocks
    compile_backend: str = "inductor"  # torch.compile backend: inductor, aot_eager (CPU tests) or eager
    find_unused_parameters: bool = False  # DDP: tolerate parameters without gradients

    def __post_init__(self) -> None:
        if self.mode not in PARALLEL_MODES:
            raise ValueError(f"parallel.mode={self.mode!r}; expected one of {PARALLEL_MODES}")
        if self.compile_backend not in COMPILE_BACKENDS:
            raise ValueError(
                f"parallel.compile_backend={self.compile_backend!r}; expected one of {COMPILE_BACKENDS}"
            )
        for name in ("param_dtype", "reduce_dtype"):
            if getattr(self, name) not in DTYPES:
                raise ValueError(f"parallel.{name}={getattr(self, name)!r}; expected one of {DTYPES}")


@dataclass
class CheckpointConfig:
    """Sharded torch.distributed.checkpoint saves under <out_dir>/checkpoints/step_<8-digit step>."""

    interval: int = 1000  # save every `interval` steps (and at the end, and on SIGTERM/SIGUSR1)
    keep_last: int = 3  # completed checkpoints kept (older ones deleted); 0 = keep all
    async_save: bool = False  # write in the background (dcp.async_save) while training continues
    resume: str = "auto"  # "auto" = the `latest` checkpoint of out_dir if any, "none", or a checkpoint dir
    init_from: str | None = None  # model weights only from this checkpoint/export dir (fine-tuning)

    def __post_init__(self) -> None:
        if self.interval < 1 or self.keep_last < 0:
            raise ValueError(
                f"checkpoint.interval={self.interval} must be >= 1, keep_last={self.keep_last} >= 0"
            )


@dataclass
class LogConfig:
    """Metrics go to <out_dir>/metrics.jsonl always and to TensorBoard when it is installed."""

    interval: int = 1  # steps between metric records
    progress: bool = True  # tqdm progress bar with ETA on rank 0
    tensorboard: bool = True  # also write TensorBoard events (if the package is installed)
    wandb: bool = False  # also log to Weights & Biases in offline mode (if installed)
    # also record forward_s / backward_s / optimizer_s / sync_s per step (rank 0's clock; benchmarks/bench_train.py)
    phase_times: bool = False


@dataclass
class TrainConfig:
    """One training run."""

    name: str = "run"  # run name (log labels)
    out_dir: str = "outputs/run"  # metrics, checkpoints and exports of this run
    model: GWMVLAConfig = field(default_factory=tiny_config)  # the model (model.configs)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)
    steps: int = 10  # optimizer steps of the whole run (a resume continues up to it)
    seed: int = 0  # model init and per-rank noise seed (rank r uses seed + r for the step noise)
    deterministic: bool = True  # torch.use_deterministic_algorithms (bitwise resume on CPU)
    max_nonfinite_steps: int = 5  # abort after this many consecutive steps with NaN/inf loss or grad norm
    max_steps_per_run: int = 0  # checkpoint and stop after this many steps of one invocation (0 = no limit)
    device: str = "auto"  # "auto" (cuda:<local_rank> if available else cpu), "cpu" or "cuda"
    # take model.state_dim/action_dim from the dataset and the world model's num_patches/token_dim/
    # num_registers and model.vggt_layer from the attached cache (each change is logged); false: they must match
    sizes_from_data: bool = True

    def __post_init__(self) -> None:
        if self.steps < 1 or self.max_nonfinite_steps < 1 or self.max_steps_per_run < 0:
            raise ValueError(
                f"steps={self.steps} and max_nonfinite_steps={self.max_nonfinite_steps} must be >= 1"
            )
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device={self.device!r}; expected auto, cpu or cuda")


def debug() -> TrainConfig:
    """Tiny model on a LIBERO-layout dataset; trains on CPU in seconds. State/action sizes: the dataset's."""
    model = tiny_config()
    model.state_dim = model.action_dim = None  # set from the dataset's spec
    return TrainConfig(
        name="debug",
        out_dir="outputs/debug",
        model=model,
        steps=8,
        data=DataConfig(batch_size=4, num_workers=0),
        optim=OptimConfig(
            lr_vlm=1e-3, lr_world_model=1e-3, lr_action_head=1e-3, lr_other=1e-3, warmup_steps=2
        ),
        checkpoint=CheckpointConfig(interval=4, keep_last=2),
    )


def main_job() -> TrainConfig:
    """The README's main job on a CPU: a small GWM-VLA trained from scratch on collected LIBERO demos (2
    processes, world-model loss on). Sizes are this project's choice for a 2-core machine: 128 px views as
    16 VLM tokens each (patch 16, 2x2 merge), a 2-layer 128-wide decoder, T = 8 steps of K = 2 latent actions.
    state/action dims and the cache's token shapes come from the data (sizes_from_data)."""
    model = tiny_config()
    model.vlm = VLMConfig(
        image_size=128,
        vocab_size=272,
        text_hidden_size=128,
        text_layers=2,
        text_heads=4,
        text_kv_heads=2,
        text_head_dim=32,
        text_intermediate_size=256,
        rope_theta=10_000.0,
        mrope_section=(6, 5, 5),
        vision_depth=2,
        vision_hidden_size=64,
        vision_heads=4,
        vision_intermediate_size=128,
        vision_num_position_embeddings=64,
        deepstack_indexes=(0,),
    )
    model.world_model = WorldModelConfig(depth=2, width=64, heads=4)
    model.action_head = ActionHeadConfig(
        depth=3, width=128, heads=4, num_inference_steps=10, time_sampling="beta", noise_samples=8
    )
    model.horizon, model.queries_per_step = 8, 2
    model.state_dim = model.action_dim = None  # set from the dataset's spec
    # from scratch on ~40 demos: without state dropout the VLM learns to ignore the images (docs/design_notes.md)
    model.state_dropout, model.image_shift = 0.5, 4
    return TrainConfig(
        name="main_job",
        out_dir="outputs/main_job/train",
        model=model,
        steps=1500,
        data=DataConfig(batch_size=8, num_workers=0, require_cache=True),
        optim=OptimConfig(
            lr_vlm=1e-3, lr_world_model=1e-3, lr_action_head=1e-3, lr_other=1e-3, warmup_steps=100
        ),
        checkpoint=CheckpointConfig(interval=500, keep_last=2),
        log=LogConfig(interval=10, tensorboard=False),
    )


def paper_pretrain_droid() -> TrainConfig:
    """DROID pretraining of the paper model on 8 GPUs (FSDP2, bf16, activation checkpointing)."""
    model = paper_config()
    model.state_dim = model.action_dim = None  # set from the dataset's spec (DROID ingest: 8 and 8)
    model.dtype = "float32"  # FSDP2 keeps fp32 master weights; bf16 compute through the MixedPrecisionPolicy
    return TrainConfig(
        name="paper_pretrain_droid",
        out_dir="outputs/paper_pretrain_droid",
        model=model,
        steps=100_000,
        data=DataConfig(roots=("data/droid",), require_cache=True, batch_size=32, num_workers=8),
        optim=OptimConfig(lr_vlm=1e-5, lr_world_model=1e-4, lr_action_head=1e-4, warmup_steps=5000),
        parallel=ParallelConfig(mode="fsdp", param_dtype="bfloat16", activation_checkpointing=True),
        checkpoint=CheckpointConfig(interval=2000, keep_last=3, async_save=True),
        log=LogConfig(interval=10),
    )


def paper_finetune_libero() -> TrainConfig:
    """LIBERO fine-tuning from a DROID checkpoint (`--checkpoint.init_from=<dir>`); state/action sizes from the
    LIBERO dataset (15-d / 7-d as `pipeline ingest libero` writes it)."""
    cfg = paper_pretrain_droid()
    cfg.name, cfg.out_dir, cfg.steps = "paper_finetune_libero", "outputs/paper_finetune_libero", 30_000
    cfg.data = DataConfig(roots=("data/libero",), require_cache=True, batch_size=16, num_workers=8)
    cfg.optim = OptimConfig(lr_vlm=5e-6, lr_world_model=5e-5, lr_action_head=5e-5, warmup_steps=1000)
    cfg.checkpoint = CheckpointConfig(interval=2000, keep_last=3, async_save=True)
    return cfg


def ablation_spatial() -> TrainConfig:
    """The paper's diagnostic setting on LIBERO-Spatial: global batch 16 (2 per GPU x 8 GPUs), 10 k steps."""
    cfg = paper_finetune_libero()
    cfg.name, cfg.out_dir, cfg.steps = "ablation_spatial", "outputs/ablation_spatial", 10_000
    cfg.data = DataConfig(roots=("data/libero_spatial",), require_cache=True, batch_size=2, num_workers=4)
    cfg.optim.warmup_steps = 500
    cfg.checkpoint.interval = 1000
    return cfg


RECIPES = {
    f.__name__: f for f in (debug, main_job, paper_pretrain_droid, paper_finetune_libero, ablation_spatial)
}


def get_recipe(name: str) -> TrainConfig:
    if name not in RECIPES:
        raise KeyError(f"unknown recipe {name!r}; known: {sorted(RECIPES)}")
    return RECIPES[name]()
