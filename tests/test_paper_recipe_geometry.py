"""The paper recipes resolve on DROID's real geometry: 180x320 frames cached at resolution 256 give 12x21 =
252 patch tokens per frame (not the 256 a square image would give), and that number reaches the paper model's
world model through the cache descriptor (train.data.fit_model_config), not through a hand-typed size."""

from __future__ import annotations

import numpy as np
import torch
from _droid_fixtures import droid_path, rlds_episode, write_rlds
from conftest import artifact

from pipeline.cache import open_cache
from pipeline.cli import main as pipeline_main
from pipeline.loader import WindowDataset
from train.data import check_cache, fit_model_config
from train.recipes import get_recipe


def test_paper_recipes_take_droid_patch_counts_from_the_cache(tmp_path):
    rng = np.random.default_rng(1)
    eps = [
        rlds_episode(rng, n, file_path=droid_path("ILIAD", "success", "2023-07-12", f"t{i}"), seed=i)
        for i, n in enumerate((3, 2))
    ]
    src = tmp_path / "droid" / "1.0.1"
    write_rlds(src / "droid-train.tfrecord-00000-of-00001", eps)
    ds = tmp_path / "ds"
    assert (
        pipeline_main(
            ["ingest", "droid", str(src), "--out", str(ds), "--image-size", "180x320", "--no-progress"]
        )
        == 0
    )
    fixture = artifact("vggt_omega_parity_a")
    assert (
        pipeline_main(
            [
                "cache-vggt",
                str(ds),
                "--checkpoint",
                str(fixture / "weights.safetensors"),
                "--config",
                str(fixture / "config.json"),
                "--resolution",
                "256",
                "--dtype",
                "int8",
                "--no-progress",
            ]
        )
        == 0
    )
    (cache_dir,) = (ds / "caches").iterdir()
    cache = open_cache(str(cache_dir))
    descriptor = cache.descriptor
    assert descriptor["num_patch_tokens"] == 12 * 21  # DROID's 16:9 frames at budget (256/16)^2 = 256

    windows = WindowDataset(str(ds), horizon=8, cache=cache)
    for name in ("paper_pretrain_droid", "paper_finetune_libero", "ablation_spatial"):
        recipe = get_recipe(name).model
        assert recipe.world_model.num_patches == 256  # the recipe's square-image default ...
        fitted, notes = fit_model_config(recipe, windows.data.spec, descriptor)
        assert fitted.world_model.num_patches == 252  # ... replaced by the cache's count, and said so
        assert any("model.world_model.num_patches: 256 -> 252" in n for n in notes)
        assert (fitted.state_dim, fitted.action_dim) == (8, 8)
        check_cache(cache, windows, fitted, name)  # the cache fits the fitted paper config
        item = windows[0]
        assert tuple(item["wm.patch_tokens"].shape) == (9, 252, descriptor["token_dim"])
        from model.world_model import LatentWorldModel

        with torch.device("meta"):  # the paper-size world model, built without memory
            wm = LatentWorldModel(fitted.world_model, 2048, fitted.queries_per_step, fitted.horizon)
        assert wm.within_step_pos.shape[0] == fitted.queries_per_step + 17 + 252
