"""FFmpeg's shared libraries for torchcodec, taken from PyAV's wheel (no system FFmpeg needed).

torchcodec (LeRobot's default video decoder) links against `libavutil.so.N`, `libavcodec.so.N`, ...; PyAV's
manylinux wheel ships FFmpeg too, but under hashed names (`av.libs/libavutil-<hash>.so.59.39.100`), so the
dynamic linker does not find them and LeRobot falls back to PyAV. `ffmpeg_library_path()` makes a folder of
links with the plain SONAMEs (`libavutil.so.59` -> PyAV's file) and returns the LD_LIBRARY_PATH entries that
let torchcodec load (that folder, then av.libs for the libraries those link to by their hashed names). The
variable must be set before the process starts: `reexec_with_ffmpeg_libs()` re-executes the current command
once with it. PyAV 15 bundles FFmpeg 7.1, which torchcodec supports; a system FFmpeg (Dockerfile) works too.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path

LIBS = ("avutil", "avcodec", "avformat", "avdevice", "avfilter", "swscale", "swresample")
MARKER = "GWM_FFMPEG_LIBS"  # set in the re-executed process: never re-execute twice


def pyav_libs_dir() -> Path | None:
    """PyAV's bundled-library folder (site-packages/av.libs), or None (a PyAV built against a system FFmpeg)."""
    try:
        import av
    except ImportError:
        return None
    folder = Path(av.__file__).resolve().parent.parent / "av.libs"
    return folder if folder.is_dir() else None


def ffmpeg_library_path(link_dir: str | Path | None = None) -> str | None:
    """LD_LIBRARY_PATH entries exposing PyAV's FFmpeg under plain SONAMEs, or None when PyAV bundles none."""
    libs = pyav_libs_dir()
    if libs is None:
        return None
    link_dir = Path(link_dir or Path(tempfile.gettempdir()) / f"gwm_ffmpeg_{os.getuid()}")
    link_dir.mkdir(parents=True, exist_ok=True)
    found = 0
    for path in sorted(libs.iterdir()):
        m = re.match(r"^lib(" + "|".join(LIBS) + r")-[0-9a-f]+\.so\.(\d+)", path.name)
        if not m:
            continue
        link = link_dir / f"lib{m.group(1)}.so.{m.group(2)}"
        if not (link.is_symlink() and os.readlink(link) == str(path)):
            tmp = link.with_name(link.name + f".tmp{os.getpid()}")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(path)
            os.replace(tmp, link)  # atomic: concurrent callers never see a half-made link
        found += 1
    return f"{link_dir}{os.pathsep}{libs}" if found == len(LIBS) else None


def reexec_with_ffmpeg_libs() -> None:
    """Re-execute this Python command with LD_LIBRARY_PATH extended by `ffmpeg_library_path()` (once; a
    no-op when PyAV bundles no FFmpeg or when already done)."""
    if os.environ.get(MARKER):
        return
    extra = ffmpeg_library_path()
    if extra is None:
        return
    env = dict(os.environ, **{MARKER: "1"})
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (extra, env.get("LD_LIBRARY_PATH", "")) if p)
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
