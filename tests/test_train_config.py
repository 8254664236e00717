"""Typed overrides, recipes, LR schedule and parameter groups (train/overrides.py, recipes.py, optim.py)."""

import math
import shlex
import subprocess
import sys

import pytest
import torch
from conftest import REPO
from train_support import StandIn

from train.optim import build_scheduler, lr_factor, param_groups
from train.overrides import ConfigError, apply_overrides, from_dict, to_dict
from train.recipes import RECIPES, OptimConfig, TrainConfig, debug, get_recipe


def test_overrides_parse_by_annotation_and_validate():
    cfg = apply_overrides(
        debug(),
        [
            "--steps=12",
            "--optim.betas",
            "0.8",
            "0.99",
            "--data.roots",
            "a",
            "b",
            "--checkpoint.init_from=None",
            "--parallel.compile",
            "true",
            "--model.world_model.depth=3",
            "--model.views=agentview",
        ],
    )
    assert cfg.steps == 12 and cfg.optim.betas == (0.8, 0.99) and cfg.data.roots == ("a", "b")
    assert cfg.checkpoint.init_from is None and cfg.parallel.compile is True
    assert cfg.model.world_model.depth == 3 and cfg.model.views == ("agentview",)
    assert debug().steps == 8  # the recipe itself is untouched
    with pytest.raises(ConfigError, match="TrainConfig has no field 'stepz'"):
        apply_overrides(debug(), ["--stepz=3"])
    with pytest.raises(ConfigError, match="--steps: invalid literal for int.*'ten'"):
        apply_overrides(debug(), ["--steps=ten"])
    with pytest.raises(ConfigError, match="--parallel.compile: 'maybe' is not a bool"):
        apply_overrides(debug(), ["--parallel.compile=maybe"])
    with pytest.raises(ConfigError, match="parallel.mode='tp'"):
        apply_overrides(debug(), ["--parallel.mode=tp"])  # __post_init__ runs on the final values
    with pytest.raises(ConfigError, match="target_view"):
        apply_overrides(debug(), ["--model.target_view=top"])  # model config validation too
    with pytest.raises(ConfigError, match="data.weights has 1 entries for 2"):
        apply_overrides(debug(), ["--data.roots", "a", "b", "--data.weights=1"])


def test_recipes_validate_and_round_trip():
    for name in RECIPES:
        cfg = get_recipe(name)
        assert from_dict(TrainConfig, to_dict(cfg)) == cfg
    assert get_recipe("ablation_spatial").steps == 10_000
    assert get_recipe("paper_pretrain_droid").parallel.mode == "fsdp"
    with pytest.raises(KeyError, match="unknown recipe"):
        get_recipe("nope")


def test_lr_schedule_warmup_cosine_floor():
    warm, total, floor = 4, 20, 0.1
    assert [lr_factor(s, warm, total, floor) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    mid = warm + (total - warm) // 2
    assert lr_factor(mid, warm, total, floor) == pytest.approx(
        floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi / 2))
    )
    assert lr_factor(total, warm, total, floor) == pytest.approx(floor)
    assert lr_factor(total + 50, warm, total, floor) == pytest.approx(floor)
    # through torch's LambdaLR on an optimizer with two peaks
    p1, p2 = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([{"params": [p1], "lr": 1e-3}, {"params": [p2], "lr": 1e-5}])
    sched = build_scheduler(opt, OptimConfig(warmup_steps=warm, min_lr_ratio=floor), total)
    for _ in range(total):
        opt.step()
        sched.step()
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-4, 1e-6])


def test_param_groups_per_module_lr_and_no_decay():
    cfg = from_dict(type(debug().model), {**to_dict(debug().model), "state_dim": 15, "action_dim": 7})
    stats = {"action": {"mean": [0.0] * 7, "std": [1.0] * 7}}
    model = StandIn(cfg, stats)
    groups = {
        g["name"]: g
        for g in param_groups(
            model, OptimConfig(lr_vlm=1.0, lr_world_model=2.0, lr_action_head=3.0, lr_other=4.0)
        )
    }
    assert {n: g["lr"] for n, g in groups.items()} == {
        "action_head": 3.0,
        "action_head.no_decay": 3.0,
        "vlm": 1.0,
        "vlm.no_decay": 1.0,
        "world_model": 2.0,
        "world_model.no_decay": 2.0,
        "other": 4.0,
        "other.no_decay": 4.0,
    }
    ids = {id(p): n for n, g in groups.items() for p in g["params"]}
    assert ids[id(model.action_head.blocks[0].fc1.weight)] == "action_head"
    assert ids[id(model.action_head.blocks[0].fc1.bias)] == "action_head.no_decay"
    assert groups["vlm.no_decay"]["weight_decay"] == 0.0 and groups["vlm"]["weight_decay"] == 0.01
    assert len(ids) == sum(1 for _ in model.parameters())  # every parameter in exactly one group


def test_cli_print_config_and_unknown_field():
    script = str(REPO / "train" / "pretrain.py")
    out = subprocess.run(
        [sys.executable, script, "--config", "ablation_spatial", "--data.batch_size=3", "--print-config"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert '"batch_size": 3' in out.stdout and '"steps": 10000' in out.stdout
    bad = subprocess.run(
        [sys.executable, script, "--config=debug", "--optim.lr=1"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "OptimConfig has no field 'lr'" in bad.stderr
    ft = subprocess.run(
        [sys.executable, str(REPO / "train" / "finetune.py"), "--config=debug"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ft.returncode == 2 and "--checkpoint.init_from" in ft.stderr


@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_lists_recipes_and_every_field_in_override_syntax(flag, capsys):
    from train.cli import main
    from train.overrides import apply_overrides, to_dict
    from train.recipes import RECIPES, get_recipe

    assert main([flag, "--config", "main_job"], default_recipe="debug") == 0
    out = capsys.readouterr().out
    assert all(name in out for name in RECIPES)
    fields = [shlex.split(line) for line in out.splitlines() if line.startswith("  --")]
    # every printed line is a valid override, and applying them all gives the recipe back
    rebuilt = apply_overrides(get_recipe("debug"), [token for field in fields for token in field])
    assert to_dict(rebuilt) == to_dict(get_recipe("main_job"))
