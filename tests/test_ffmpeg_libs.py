"""torchcodec (LeRobot's default decoder) loads FFmpeg from PyAV's wheel through common.ffmpeg_libs, and decodes
the same frames as PyAV."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest


def test_torchcodec_decodes_with_pyavs_ffmpeg(tmp_path):
    import av

    from common.ffmpeg_libs import ffmpeg_library_path

    path = ffmpeg_library_path(tmp_path / "links")
    if path is None:
        pytest.skip("this PyAV bundles no FFmpeg (built against a system one)")
    video = tmp_path / "v.mp4"
    rng = np.random.default_rng(0)
    with av.open(str(video), "w") as out:
        stream = out.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for _ in range(5):
            frame = av.VideoFrame.from_ndarray(
                rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), format="rgb24"
            )
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    with av.open(str(video)) as f:
        expected = np.stack([fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)])
    np.save(tmp_path / "expected.npy", expected)
    code = f"""
import numpy as np
from torchcodec.decoders import VideoDecoder
frames = VideoDecoder({str(video)!r})[:].permute(0, 2, 3, 1).numpy()   # [T, H, W, 3]
expected = np.load({str(tmp_path / "expected.npy")!r})
assert frames.shape == expected.shape, (frames.shape, expected.shape)
print("max diff", int(np.abs(frames.astype(int) - expected).max()))
"""
    env = dict(os.environ, LD_LIBRARY_PATH=os.pathsep.join([path, os.environ.get("LD_LIBRARY_PATH", "")]))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    diff = int(run.stdout.split("max diff")[1])
    assert diff <= 2, (
        run.stdout
    )  # the same FFmpeg decodes; only the YUV -> RGB conversion may round differently
    # the links are plain SONAMEs to PyAV's files
    links = sorted(os.listdir(tmp_path / "links"))
    assert "libavutil.so.59" in links or any(n.startswith("libavutil.so.") for n in links)
