"""Typed configs and named recipes of encoder pretraining (`train/pretrain_encoder.py`): the VGGT-Omega model
(aggregator + camera head + dense head) trained with VGGT's camera and depth losses on multi-view RGB, the
simulator's depth and the stored cameras of dataset shards. Recipes: encoder_debug, encoder_embedded,
encoder_main_job. Select one with `--config <name>`, change fields with `--section.field=value`."""

from __future__ import annotations

from dataclasses import dataclass, field

from model.vggt_omega.config import AggregatorConfig, BackboneConfig
from model.vggt_omega.heads import CameraHeadConfig, DenseHeadConfig, VGGTOmegaConfig
from model.vggt_omega.losses import GeometryLossConfig
from train.recipes import CheckpointConfig, LogConfig, ParallelConfig


@dataclass
class EncoderModelConfig:
    """The model's size and initialisation; the defaults are the embedded encoder's (model/vggt_omega/
    embedded.py), so seed 0 starts from exactly the embedded random-init model."""

    embed_dim: int = 64  # aggregator token width D (tokens are 2 D wide)
    depth: int = 4  # aggregator layers (frame + inter-frame block pairs)
    num_heads: int = 4  # aggregator attention heads
    register_attention: tuple[int, ...] = (1,)  # inter-frame blocks on the camera + register tokens only
    backbone_depth: int = 2  # DINOv3 patch-embed blocks
    backbone_heads: int = 4  # DINOv3 attention heads
    camera_trunk_depth: int = 2  # camera head self-attention blocks
    camera_heads: int = 16  # camera head attention heads
    dense_features: int = 8  # dense head fusion channels
    dense_channels: tuple[int, int, int, int] = (8, 16, 32, 32)  # dense head channels after each projection
    dense_layers: tuple[int, int, int, int] = (0, 1, 2, 3)  # aggregator layers the dense head reads
    init_seed: int = 0  # the embedded init recipe from this seed (heads from seed + 1, + 2)

    def __post_init__(self) -> None:
        self.vggt_config()  # every size rule of the model's own configs, with their messages

    def vggt_config(self) -> VGGTOmegaConfig:
        """The VGGT-Omega config of this size (every aggregator layer cached, as the embedded encoder)."""
        backbone = BackboneConfig(
            embed_dim=self.embed_dim, depth=self.backbone_depth, num_heads=self.backbone_heads
        )
        aggregator = AggregatorConfig(
            embed_dim=self.embed_dim,
            depth=self.depth,
            num_heads=self.num_heads,
            register_attention_block_indices=tuple(self.register_attention),
            cached_layer_indices=tuple(range(self.depth)),
            backbone=backbone,
        )
        width = 2 * self.embed_dim
        return VGGTOmegaConfig(
            aggregator=aggregator,
            camera_head=CameraHeadConfig(
                dim_in=width, trunk_depth=self.camera_trunk_depth, num_heads=self.camera_heads
            ),
            dense_head=DenseHeadConfig(
                dim_in=width,
                features=self.dense_features,
                out_channels=self.dense_channels,
                intermediate_layer_idx=self.dense_layers,
            ),
        )


@dataclass
class EncoderDataConfig:
    """Frames of dataset directories with ground-truth depth and cameras on every view used."""

    roots: tuple[str, ...] = ()  # dataset directories (`pipeline ingest robosuite --depth` with cameras)
    views: tuple[str, ...] = ()  # view names or roles, fed jointly per timestep; empty = every view
    every_view_first: bool = True  # each frame once with each view first (the reference camera)
    resolution: int = 64  # model input: (R / 16)^2 patches per view (cache-vggt --resolution)
    frame_stride: int = 1  # every k-th frame of each episode
    batch_size: int = 8  # per-rank samples per step
    num_workers: int = 0  # DataLoader worker processes per rank
    seed: int = 0  # data-order seed: the order is a function of (seed, epoch) only

    def __post_init__(self) -> None:
        if self.resolution <= 0 or self.resolution % 16:
            raise ValueError(f"data.resolution={self.resolution} must be a positive multiple of 16")
        if self.frame_stride < 1 or self.batch_size < 1 or self.num_workers < 0:
            raise ValueError(
                f"data.frame_stride={self.frame_stride} and data.batch_size={self.batch_size} must be >= 1, "
                f"data.num_workers={self.num_workers} >= 0"
            )


@dataclass
class EncoderOptimConfig:
    """AdamW, linear warm-up then cosine decay to a floor, global gradient-norm clipping."""

    lr: float = 1e-3  # peak learning rate
    weight_decay: float = 0.05  # decoupled weight decay on matrices (not on biases, norms, tokens)
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    eps: float = 1e-8  # AdamW epsilon
    warmup_steps: int = 100  # linear warm-up from 0
    min_lr_ratio: float = 0.01  # cosine floor as a fraction of the peak
    grad_clip: float = 1.0  # max global gradient norm; 0 = no clipping

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.warmup_steps < 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(
                f"optim.lr={self.lr} must be > 0, warmup_steps={self.warmup_steps} >= 0, min_lr_ratio="
                f"{self.min_lr_ratio} in [0, 1]"
            )


@dataclass
class EncoderCheckpointConfig(CheckpointConfig):
    """Sharded DCP saves under <out_dir>/checkpoints/step_<8-digit step> (train/checkpoint.py)."""

    init_from: str | None = None  # start from these official-layout VGGT-Omega weights (.pt / .safetensors)


@dataclass
class EncoderTrainConfig:
    """One encoder pretraining run; its output is <out_dir>/encoder.safetensors (the official key layout)."""

    name: str = "encoder"  # run name (log labels)
    out_dir: str = "outputs/encoder"  # metrics, checkpoints and the exported encoder of this run
    model: EncoderModelConfig = field(default_factory=EncoderModelConfig)
    data: EncoderDataConfig = field(default_factory=EncoderDataConfig)
    loss: GeometryLossConfig = field(default_factory=GeometryLossConfig)
    optim: EncoderOptimConfig = field(default_factory=EncoderOptimConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)  # DDP over the torchrun processes
    checkpoint: EncoderCheckpointConfig = field(default_factory=EncoderCheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)
    steps: int = 10  # optimizer steps of the whole run (a resume continues up to it)
    seed: int = 0  # seed of the global RNG on rank 0 (rank r: seed + r)
    deterministic: bool = True  # torch.use_deterministic_algorithms (bitwise resume on CPU)
    max_nonfinite_steps: int = 5  # abort after this many consecutive steps with NaN/inf loss or grad norm
    max_steps_per_run: int = 0  # checkpoint and stop after this many steps of one invocation (0 = no limit)
    device: str = "auto"  # "auto" (cuda:<local_rank> if available else cpu), "cpu" or "cuda"

    def __post_init__(self) -> None:
        if self.steps < 1 or self.max_nonfinite_steps < 1 or self.max_steps_per_run < 0:
            raise ValueError(
                f"steps={self.steps} and max_nonfinite_steps={self.max_nonfinite_steps} must be >= 1, "
                f"max_steps_per_run={self.max_steps_per_run} >= 0"
            )
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device={self.device!r}; expected auto, cpu or cuda")
        if self.parallel.mode != "ddp":
            raise ValueError(f"parallel.mode={self.parallel.mode!r}: encoder pretraining runs DDP only")


def encoder_debug() -> EncoderTrainConfig:
    """The embedded size at 32 px, 4 steps of batch 2 (tests; trains on CPU in seconds)."""
    return EncoderTrainConfig(
        name="encoder_debug",
        out_dir="outputs/encoder_debug",
        data=EncoderDataConfig(resolution=32, batch_size=2),
        optim=EncoderOptimConfig(warmup_steps=1),
        steps=4,
        checkpoint=EncoderCheckpointConfig(interval=2, keep_last=2),
        log=LogConfig(interval=1, tensorboard=False),
    )


def encoder_embedded() -> EncoderTrainConfig:
    """The embedded encoder trained on a CPU: 64 px views (the main job's cache resolution), batch 8 per
    process, sized for about half an hour on 2 processes of this project's 2-core machine."""
    return EncoderTrainConfig(
        name="encoder_embedded",
        out_dir="outputs/encoder_embedded",
        steps=3000,
        optim=EncoderOptimConfig(lr=1e-3, warmup_steps=100),
        checkpoint=EncoderCheckpointConfig(interval=500, keep_last=2),
        log=LogConfig(interval=10, tensorboard=False),
    )


def encoder_main_job() -> EncoderTrainConfig:
    """`scripts/main_job.py --encoder trained`: encoder_embedded on the main job's own demos re-rendered with
    depth (fewer steps: the stage's cost is added to the main job's)."""
    cfg = encoder_embedded()
    cfg.name, cfg.out_dir, cfg.steps = "encoder_main_job", "outputs/main_job/encoder", 1500
    return cfg


ENCODER_RECIPES = {f.__name__: f for f in (encoder_debug, encoder_embedded, encoder_main_job)}


def get_encoder_recipe(name: str) -> EncoderTrainConfig:
    if name not in ENCODER_RECIPES:
        raise KeyError(f"unknown recipe {name!r}; known: {sorted(ENCODER_RECIPES)}")
    return ENCODER_RECIPES[name]()
