"""`pipeline cache-vggt --layers`: several aggregator layers in one cache from one forward pass — each layer's
tokens equal a single-layer cache's, the training reader takes the last listed, the dry run counts them all."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    from libero_fixtures import ingested_two_demos

    from pipeline.cli import main

    ds = ingested_two_demos(tmp_path_factory.mktemp("layers"), size=32)
    base = ["cache-vggt", str(ds), "--encoder", "embedded", "--resolution", "32", "--no-progress"]
    made = {}
    for name, extra in (
        ("multi", ["--layers", "1", "3", "--frame-stride", "2"]),
        ("l1", ["--layer", "1"]),
        ("l3", ["--layer", "3"]),
    ):
        before = set((ds / "caches").iterdir()) if (ds / "caches").exists() else set()
        extra = extra if name == "multi" else [*extra, "--frame-stride", "2"]
        assert main([*base, *extra]) == 0
        (made[name],) = set((ds / "caches").iterdir()) - before
    return ds, made


def test_each_layer_equals_its_single_layer_cache(caches):
    from pipeline.cache import open_cache

    ds, made = caches
    multi, one, three = (open_cache(str(made[k])) for k in ("multi", "l1", "l3"))
    assert "-L1+3-" in made["multi"].name and multi.layers == [1, 3] and multi.layer == 3
    assert multi.descriptor["num_patch_tokens"] == one.descriptor["num_patch_tokens"] == 4  # 2x2 at 32 px
    for ep in range(2):
        for t in range(0, int(multi.dataset.lengths[ep]), 2):
            got = multi.read_layers(ep, t)
            for layer, single in ((1, one), (3, three)):
                window = single.read_window(ep, t, 1)
                assert torch.equal(got[layer][0], window["wm.patch_tokens"][0]), (ep, t, layer)
                assert torch.equal(got[layer][1], window["wm.register_tokens"][0]), (ep, t, layer)
        for t in (0, 3):  # the training reader: the last listed layer, windows as before
            a, b = multi.read_window(ep, t, 2), three.read_window(ep, t, 2)
            assert all(torch.equal(a[k], b[k]) for k in a)


def test_missing_layers_and_uncached_frames_are_named(caches):
    from pipeline.cache import open_cache
    from pipeline.schema import FormatError

    ds, made = caches
    multi = open_cache(str(made["multi"]))
    with pytest.raises(FormatError, match=r"holds layers \[1, 3\]; layers \[0, 2\] are missing"):
        multi.read_layers(0, 0, [0, 1, 2])
    with pytest.raises(FormatError, match="frame 1 of episode 0 is not cached .stride 2"):
        multi.read_layers(0, 1)


def test_dry_run_counts_every_layer_and_bad_options_stop(caches, capsys):
    from pipeline.cli import main

    ds, made = caches
    base = ["cache-vggt", str(ds), "--encoder", "embedded", "--resolution", "32", "--dry-run"]
    from pipeline.cache import projected_size
    from pipeline.cli import parse_command
    from pipeline.dataset import ShardedDataset

    sizes = {}
    for name, extra in (("one", ["--layer", "3"]), ("four", ["--layers", "0", "1", "2", "3"])):
        assert main([*base, *extra]) == 0
        assert f"x {1 if name == 'one' else 4} layer(s) x" in capsys.readouterr().out
        sizes[name] = projected_size(ShardedDataset(str(ds)), parse_command([*base, *extra])[2])[
            "total_bytes"
        ]
    assert sizes["four"] == 4 * sizes["one"]
    stored = sum(f.stat().st_size for f in made["multi"].glob("*.tokens"))
    single = sum(f.stat().st_size for f in made["l3"].glob("*.tokens"))
    assert 1.8 * single < stored < 2.2 * single  # two layers on disk
    assert main([*base[:-1], "--layer", "1", "--layers", "1", "3"]) == 2
    assert "--layer or --layers" in capsys.readouterr().err
    assert main([*base[:-1], "--layers", "1", "9"]) == 2
    assert "9 outside [0, 4)" in capsys.readouterr().err


def test_probe_runs_the_dense_head_on_a_multi_layer_cache(caches, tmp_path, capsys):
    """`pipeline probe --cache`: the dense head on the cached target-view layers gives the depth of the probe
    that runs the images through the whole model (the dense head decodes every view on its own)."""
    import cv2
    import numpy as np

    from pipeline.cli import main

    ds, made = caches
    base = ["cache-vggt", str(ds), "--encoder", "embedded", "--resolution", "32", "--no-progress"]
    before = set((ds / "caches").iterdir())
    assert main([*base, "--layers", "0", "1", "2", "3", "--dtype", "fp16"]) == 0
    (heads_cache,) = set((ds / "caches").iterdir()) - before
    probe = [
        "probe",
        str(ds),
        "--encoder",
        "embedded",
        "--resolution",
        "32",
        "--episodes",
        "1",
        "--frames",
        "0,4",
    ]
    assert main([*probe, "--out", str(tmp_path / "cached"), "--cache", heads_cache.name]) == 0
    assert main([*probe, "--out", str(tmp_path / "images"), "--views", "eye_in_hand,agentview"]) == 0
    for t in (0, 4):
        depths = []
        for name in ("cached", "images"):
            meta = __import__("json").loads((tmp_path / name / "probe.json").read_text())
            frame = tmp_path / name / "episode_000001" / f"frame_{t:06d}"
            png = cv2.imread(str(frame / "eye_in_hand_depth.png"), cv2.IMREAD_UNCHANGED)
            depths.append(png / 65535 * meta["episodes"]["1"]["frames"][str(t)]["depth_max"])
        np.testing.assert_allclose(depths[0], depths[1], rtol=2e-2, atol=1e-3 * depths[1].max())
    assert not list((tmp_path / "cached" / "episode_000001" / "frame_000000").glob("*.ply"))  # no cameras
    code = main(
        [*probe, "--out", str(tmp_path / "bad"), "--cache", made["multi"].name]
    )  # layers 1 and 3 only
    assert code == 2 and "[0, 2] missing" in capsys.readouterr().err and not (tmp_path / "bad").exists()
