"""`pipeline probe`: VGGT-Omega's heads on dataset frames -> depth / confidence PNGs, PLY and a COLMAP
reconstruction (read back with pycolmap), a contact sheet; the embedded heads model; bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

ARTIFACTS = Path(__file__).parent / "artifacts" / "vggt_omega_heads_parity_a"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from libero_fixtures import ingested_two_demos

    return ingested_two_demos(tmp_path_factory.mktemp("probe"), size=32)


def _probe(dataset, out, *extra):
    from pipeline.cli import main

    return main(["probe", str(dataset), "--out", str(out), "--resolution", "32", *map(str, extra)])


def _fixture_args():
    return ["--checkpoint", ARTIFACTS / "weights.safetensors", "--model-config", ARTIFACTS / "config.json"]


def test_probe_outputs_agree_with_the_model_and_each_other(dataset, tmp_path):
    import pycolmap

    from model.vggt_omega.checkpoint import load_vggt_omega
    from model.vggt_omega.heads import VGGTOmegaConfig
    from model.vggt_omega.preprocess import preprocess_views
    from pipeline.dataset import ShardedDataset

    out = tmp_path / "probe"
    assert (
        _probe(dataset, out, *_fixture_args(), "--episodes", "1", "--frames", "0,6", "--max-points", 300) == 0
    )
    summary = json.loads((out / "probe.json").read_text())
    assert summary["encoder"] == "vggt-omega" and summary["views"] == ["agentview", "eye_in_hand"]

    # the model's own outputs on the same frame, computed here from the fixture's weights
    config = VGGTOmegaConfig.from_fixture_config(json.loads((ARTIFACTS / "config.json").read_text()))
    model = load_vggt_omega(ARTIFACTS / "weights.safetensors", config)
    ds = ShardedDataset(str(dataset))
    images = preprocess_views([ds.frame(1, v, 6) for v in ("agentview", "eye_in_hand")], 32, 16)
    with torch.no_grad():
        ref = model(images[None])
    depth = ref["depth"][0, ..., 0].double().numpy()  # [S, H, W]
    height, width = depth.shape[1:]

    frame = out / "episode_000001" / "frame_000006"
    meta = summary["episodes"]["1"]["frames"]["6"]
    rec = pycolmap.Reconstruction(str(frame / "colmap"))
    assert rec.num_cameras() == 2 and rec.num_images() == 2 and rec.num_points3D() == meta["points"] == 300
    for i, view in enumerate(("agentview", "eye_in_hand")):
        # 16-bit depth PNG = depth / depth_max * 65535
        png = cv2.imread(str(frame / f"{view}_depth.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == (height, width)
        np.testing.assert_allclose(png / 65535 * meta["depth_max"], depth[i], atol=meta["depth_max"] / 65535)
        # the camera: pinhole from the pose encoding's field of view, principal point at the centre
        fov_h, fov_w = ref["pose_enc"][0, i, 7].item(), ref["pose_enc"][0, i, 8].item()
        camera = rec.images[i + 1].camera
        focal = [(width / 2) / np.tan(fov_w / 2), (height / 2) / np.tan(fov_h / 2)]
        expected = [*focal, width / 2 + 0.5, height / 2 + 0.5]  # COLMAP's pixel centres at +0.5
        np.testing.assert_allclose(camera.params, expected, rtol=1e-5)
        assert rec.images[i + 1].name == f"{view}_image.png"

    # every PLY point = a COLMAP point, and each lies on a pixel ray of one camera at that pixel's depth
    ply = pycolmap.Reconstruction()
    ply.import_PLY(str(frame / "points.ply"))
    got = sorted(tuple(np.round(p.xyz, 4)) + tuple(p.color) for p in ply.points3D.values())
    assert got == sorted(tuple(np.round(p.xyz, 4)) + tuple(p.color) for p in rec.points3D.values())
    for point in list(rec.points3D.values())[::10]:
        hits = []
        for i in range(2):
            image = rec.images[i + 1]
            cam = image.cam_from_world() * point.xyz  # camera-frame point
            uv = image.camera.img_from_cam(cam)
            if uv is None:  # behind this camera
                continue
            col, row = uv - 0.5  # COLMAP's pixel centres sit at +0.5
            if abs(col - round(col)) < 1e-2 and abs(row - round(row)) < 1e-2:
                r, c = int(round(row)), int(round(col))
                if 0 <= r < height and 0 <= c < width:
                    pixel = images[i, :, r, c].numpy()  # the model's input pixel
                    rgb = np.clip(np.rint(pixel * 255), 0, 255)
                    on_ray = abs(cam[2] - depth[i, r, c]) <= 1e-3 * max(1.0, depth[i, r, c])
                    hits.append(on_ray and np.array_equal(point.color, rgb))
        assert any(hits), point.xyz

    sheet = cv2.imread(str(out / "episode_000001" / "contact_sheet.png"))
    assert sheet.shape == (2 * height, 2 * 3 * width, 3)  # 2 frames x (2 views x image, depth, conf)


def test_embedded_heads_share_the_cache_encoder_and_run(dataset, tmp_path):
    from model.vggt_omega.embedded import build_embedded, build_embedded_with_heads, weights_sha256

    model = build_embedded_with_heads(0)
    assert weights_sha256(model.aggregator) == weights_sha256(build_embedded(0))  # the cached tokens' encoder
    out = tmp_path / "embedded"
    assert _probe(dataset, out, "--encoder", "embedded", "--episodes", "0,1", "--every", 4) == 0
    summary = json.loads((out / "probe.json").read_text())
    assert summary["encoder"] == "embedded" and "NOT" in summary["note"]
    assert sorted(summary["episodes"]["0"]["frames"]) == ["0", "4", "8"]
    assert sorted(summary["episodes"]["1"]["frames"]) == ["0", "4"]


def test_bad_input_is_named_and_leaves_nothing(dataset, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    out = tmp_path / "p"
    assert _probe(dataset, out, "--encoder", "embedded", "--episodes", "1", "--frames", "0,7") == 2
    assert "episode 1 has 7 frames" in capsys.readouterr().err
    assert _probe(dataset, out, "--encoder", "embedded", "--episodes", "5") == 2
    assert "episode 5 is out of range [0, 2)" in capsys.readouterr().err
    assert _probe(dataset, out, "--encoder", "embedded", "--views", "wrist") == 2
    assert "'wrist'" in capsys.readouterr().err
    trunk_only = tmp_path / "aggregator_only.safetensors"
    weights = load_file(ARTIFACTS / "weights.safetensors")
    save_file({k: v for k, v in weights.items() if k.startswith("aggregator.")}, trunk_only)
    code = _probe(
        dataset, out, "--checkpoint", trunk_only, "--model-config", ARTIFACTS / "config.json", "--frames", "0"
    )
    err = capsys.readouterr().err
    assert code == 2 and "camera_head." in err and "dense_head." in err and trunk_only.name in err
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == [trunk_only.name]  # nothing partial
    out.mkdir()
    assert _probe(dataset, out, "--encoder", "embedded", "--frames", "0") == 2
    assert "--overwrite" in capsys.readouterr().err
