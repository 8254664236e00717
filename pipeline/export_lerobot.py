"""`pipeline export lerobot DATASET --out DIR`: a dataset directory -> a LeRobot v3.0 dataset that LeRobot's own
readers and trainers load, written by lerobot's own writer (`LeRobotDataset.create` / `add_frame` /
`save_episode` / `finalize`), so the files, the video encoding and `meta/stats.json` are lerobot's.

Features (docs/format.md, "Export to LeRobot"):
- `observation.images.<view>`: video (lerobot's encoder and its default settings, `--vcodec` passed through)
  or PNG images (`--images`), decoded from the shards;
- `observation.state`, `action`: float32 with the dataset's names; `task`: the episode's task string;
- `timestamp`: the dataset's frame times from each episode's first frame (t / fps where it has none);
- `observation.cameras.<view>.intrinsics` float32 [4] (fx, fy, cx, cy) and `.extrinsics` float32 [16]
  (camera-to-world 4x4, OpenCV axes, row-major), for each part of a camera the view declares.

The episodes are split into parts of `--episodes-per-part` consecutive episodes; `--workers` processes write
one part each at a time, every part a complete LeRobot dataset under the work directory `.<OUT>.export/` beside
OUT (a part is written under a temporary name, renamed when finalized, then recorded with its files' sizes and
sha256). When every part is complete, lerobot's `aggregate_datasets` merges them (a single part is taken as
it is), and the result is renamed to OUT with `meta/gwm_export.json` (what was exported, and how). A killed
export resumes on rerun: complete parts are kept, everything else is redone; the same command gives the same
bytes. The dataset is checked before anything is written: `pipeline verify`'s checks (checksums, index,
every episode's arrays, frame times and cameras, random windows), then what LeRobot needs (an integer fps,
a codec that encodes, with video frame times on its 1 / fps grid).
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common.contract import ACTION_KEY, STATE_KEY
from common.exitcodes import BadInput
from pipeline.dataset import ShardedDataset
from pipeline.fsutil import OutputLock, atomic_write_bytes, join, read_sidecar, sha256_file
from pipeline.options import LeRobotExportOptions, content_options
from pipeline.schema import DESCRIPTOR_FILE, dumps, load_json
from pipeline.sources.base import BadEpisode
from pipeline.sources.lerobot import IMAGE_PREFIX, TOLERANCE_S, _offline

CAMERA_PREFIX = "observation.cameras."  # + "<view>.intrinsics" / "<view>.extrinsics"
INTRINSICS_NAMES = ["fx", "fy", "cx", "cy"]
EXTRINSICS_NAMES = [f"m{row}{col}" for row in range(4) for col in range(4)]  # row-major 4x4
MARKER = "meta/gwm_export.json"  # in OUT: the plan it was written from (resume / rerun check)
PLAN_FILE = "plan.json"
PARTS_DIR = "parts"
FORMAT = "lerobot-v3.0"


@dataclass(frozen=True)
class Layout:
    """What every part writes: LeRobot features, fps, robot type, the camera parts exported."""

    features: dict[str, dict[str, Any]]
    fps: int
    robot_type: str
    cameras: tuple[tuple[str, str], ...]  # (view, "intrinsics" | "extrinsics") exported


def quiet_encoders() -> None:
    """SVT-AV1's banner (a dozen info lines per encoded video) and libav's info notes ("moving the moov atom")
    are not shown; their warnings and errors are (`SVT_LOG` from the environment wins)."""
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's levels: 1 error, 2 warn, 3 info (its default)
    av.logging.set_libav_level(av.logging.WARNING)


@contextlib.contextmanager
def no_map_bars():
    """Without Hugging Face datasets' "Map" bars: lerobot's save_episode builds each episode's table through
    datasets, one bar per episode under the export's own bar (restored afterwards)."""
    import datasets
    from datasets.utils.logging import is_progress_bar_enabled

    was = is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was:
            datasets.enable_progress_bars()


def work_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.export"


def part_name(index: int) -> str:
    return f"part-{index:05d}"


# ---------------------------------------------------------------------------------------------------------
# checks (all before anything is written)


def _where(ds: ShardedDataset, e: int) -> tuple[str, str]:
    """(file, episode key) of episode e for BadEpisode."""
    ep = ds.episodes[e]
    return join(ds.root, ep["shard"]), ep["key"]


def frame_times(ds: ShardedDataset, e: int, fps: int, opts: LeRobotExportOptions) -> np.ndarray | None:
    """float64 [T] seconds from the episode's first frame for the `timestamp` column, or None where lerobot's
    own t / fps is written (`--timestamps grid`, or a dataset without frame times). With video, times farther
    than LeRobot's tolerance from t / fps are refused: its reader looks for the video frame at the row's
    timestamp in a constant-rate video (the times themselves are checked by `pipeline verify`)."""
    ns = None if opts.timestamps == "grid" else ds.timestamps(e)
    if ns is None:
        return None
    seconds = (ns - ns[0]) / 1e9  # int64 differences are exact
    if not opts.images:
        off = np.abs(seconds - np.arange(len(ns)) / fps)
        if off.max() > TOLERANCE_S:
            t = int(np.argmax(off))
            file, key = _where(ds, e)
            raise BadEpisode(
                file,
                key,
                "timestamps",
                f"frame {t} is at {seconds[t]:.6f} s, {off[t] * 1e3:.3f} ms from t / fps = {t / fps:.6f} s; "
                f"LeRobot's video reader looks for frame t within {TOLERANCE_S} s of its timestamp in a "
                f"video of {fps} frames/s: pass --images to keep the frame times, or --timestamps grid to "
                "write t / fps",
            )
    return seconds


def camera_arrays(ds: ShardedDataset, e: int, layout: Layout) -> dict[str, np.ndarray]:
    """{feature key: float32 [T, 4] intrinsics or [T, 16] extrinsics (row-major)} of episode e's exported
    cameras (the parts its views declare; `pipeline verify` has checked them)."""
    out = {}
    T = int(ds.lengths[e])
    for view, part in layout.cameras:
        cam = ds.camera(e, view)
        value = None if cam is None else getattr(cam, part)
        if value is None:
            file, key = _where(ds, e)
            raise BadEpisode(file, key, f"cameras.{view}.{part}", "missing (the dataset declares it)")
        out[f"{CAMERA_PREFIX}{view}.{part}"] = np.asarray(value, np.float32).reshape(T, -1)
    return out


def check_dataset(ds: ShardedDataset, opts: LeRobotExportOptions) -> Layout:
    """`pipeline verify`'s checks, then what LeRobot needs (an encoder for --vcodec, an integer fps, frame
    times it can read videos at); returns the layout every part writes. Raises BadEpisode / BadInput (exit 2)."""
    from pipeline.inspect import verify

    if not opts.images:
        _encoder(opts)  # an unknown or unavailable --vcodec stops here
    problems = verify(ds, progress=opts.progress)
    if problems:
        raise BadInput(f"{ds.root}: `pipeline verify` finds problems: " + "; ".join(problems[:5]))
    spec = ds.spec
    if not float(spec.fps).is_integer():
        raise BadEpisode(
            join(ds.root, DESCRIPTOR_FILE), "-", "spec.fps", f"{spec.fps}: LeRobot v3 stores an integer fps"
        )
    fps = int(spec.fps)
    if spec.timestamps and opts.timestamps == "frames" and not opts.images:
        for e in tqdm(
            range(len(ds.episodes)), desc="check frame times", unit="episode", disable=not opts.progress
        ):
            frame_times(ds, e, fps, opts)
    kind = "image" if opts.images else "video"
    features: dict[str, dict[str, Any]] = {}
    for v in spec.views:
        features[IMAGE_PREFIX + v.name] = {
            "dtype": kind,
            "shape": (v.height, v.width, 3),
            "names": ["height", "width", "channels"],
        }
    for key, dims in ((STATE_KEY, spec.state_names), (ACTION_KEY, spec.action_names)):
        features[key] = {"dtype": "float32", "shape": (len(dims),), "names": list(dims)}
    cameras = []
    for v in [] if opts.no_cameras else spec.views:
        for part, names in (("intrinsics", INTRINSICS_NAMES), ("extrinsics", EXTRINSICS_NAMES)):
            if getattr(v, part):
                cameras.append((v.name, part))
                features[f"{CAMERA_PREFIX}{v.name}.{part}"] = {
                    "dtype": "float32",
                    "shape": (len(names),),
                    "names": names,
                }
    return Layout(features, fps, spec.robot_type, tuple(cameras))


def _encoder(opts: LeRobotExportOptions):
    """lerobot's RGB encoder settings with --vcodec (None: lerobot's defaults); a bad codec is BadInput."""
    if opts.vcodec is None:
        return None
    from lerobot.configs import RGBEncoderConfig

    try:
        return RGBEncoderConfig(vcodec=opts.vcodec)
    except (ValueError, ImportError) as e:
        raise BadInput(f"--vcodec {opts.vcodec}: {e}") from None


# ---------------------------------------------------------------------------------------------------------
# one part (runs in a worker process)


def _part_files(root: Path) -> list[dict[str, Any]]:
    return [
        {"file": str(p.relative_to(root)), "bytes": p.stat().st_size, "sha256": sha256_file(p)}
        for p in sorted(root.rglob("*"))
        if p.is_file()
    ]


def part_complete(work: Path, index: int) -> bool:
    """The part's sidecar exists and every file it lists has its recorded size and sha256."""
    side = read_sidecar(work / PARTS_DIR / f"{part_name(index)}.json")
    root = work / PARTS_DIR / part_name(index)
    if side is None or not isinstance(side.get("files"), list):
        return False
    for row in side["files"]:
        rel = Path(str(row.get("file")))
        if rel.is_absolute() or ".." in rel.parts:
            return False
        path = root / rel
        if (
            not path.is_file()
            or path.stat().st_size != row.get("bytes")
            or sha256_file(path) != row.get("sha256")
        ):
            return False
    return True


def remove_part(work: Path, index: int) -> None:
    parts = work / PARTS_DIR
    (parts / f"{part_name(index)}.json").unlink(missing_ok=True)
    for d in (parts / part_name(index), parts / f".{part_name(index)}.tmp"):
        shutil.rmtree(d, ignore_errors=True)


def export_part(
    dataset: str,
    opts: LeRobotExportOptions,
    layout: Layout,
    work: Path,
    index: int,
    episodes: tuple[int, int],
    on_episode: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Write episodes [first, last] as one LeRobot dataset `parts/part-NNNNN` through lerobot's writer, then its
    sidecar. `on_episode(frames)` is called after each saved episode (the in-process progress bar)."""
    _offline()
    quiet_encoders()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = ShardedDataset(dataset, check_index=False)  # the driver's verify checked it (a part opens it again)
    parts = work / PARTS_DIR
    tmp, final = parts / f".{part_name(index)}.tmp", parts / part_name(index)
    shutil.rmtree(tmp, ignore_errors=True)
    out = LeRobotDataset.create(
        repo_id=repo_id(opts),
        fps=layout.fps,
        features=layout.features,
        root=tmp,
        robot_type=layout.robot_type,
        use_videos=not opts.images,
        video_backend="pyav",  # the decoder it would read back with: no torchcodec probe while writing
        rgb_encoder=None if opts.images else _encoder(opts),
    )
    try:
        with no_map_bars():
            _write_episodes(ds, out, opts, layout, episodes, on_episode)
        out.finalize()
    except BaseException:
        with contextlib.suppress(Exception):
            out.finalize()  # stops lerobot's writer threads before its files go
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    frames = int(ds.lengths[episodes[0] : episodes[1] + 1].sum())
    os.replace(tmp, final)
    side = {"part": index, "episodes": list(episodes), "frames": frames, "files": _part_files(final)}
    atomic_write_bytes(parts / f"{part_name(index)}.json", dumps(side))
    return {"part": index, "episodes": episodes[1] - episodes[0] + 1, "frames": frames}


def _write_episodes(
    ds: ShardedDataset,
    out: Any,
    opts: LeRobotExportOptions,
    layout: Layout,
    episodes: tuple[int, int],
    on_episode: Callable[[int], None] | None,
) -> None:
    """add_frame every frame of episodes [first, last] into lerobot's writer `out` (a LeRobotDataset in write
    mode), save_episode after each episode."""
    for e in range(episodes[0], episodes[1] + 1):
        state, action = ds.arrays(e)  # [T, Ds], [T, Da] float32
        T = len(action)
        seconds = frame_times(ds, e, layout.fps, opts)
        cameras = camera_arrays(ds, e, layout)  # {feature key: [T, 4] / [T, 16]}
        task = ds.episodes[e]["task"]
        for t in range(T):
            frame: dict[str, Any] = {IMAGE_PREFIX + v: ds.frame(e, v, t) for v in ds.view_names}
            frame[STATE_KEY] = state[t]
            frame[ACTION_KEY] = action[t]
            for key, values in cameras.items():
                frame[key] = values[t]
            frame["task"] = task
            out.add_frame(frame)
        if seconds is not None:
            # add_frame fills `timestamp` with t / fps and takes no other; the frame times replace them in the
            # episode buffer save_episode writes (docs/design_notes.md, "LeRobot export")
            out.writer.episode_buffer["timestamp"] = [float(s) for s in seconds]
        out.save_episode(parallel_encoding=False)  # SVT-AV1 threads itself; --workers add processes
        if on_episode is not None:
            on_episode(T)


# ---------------------------------------------------------------------------------------------------------
# the driver


def repo_id(opts: LeRobotExportOptions) -> str:
    return opts.repo_id or f"local/{Path(opts.out).resolve().name}"


def make_plan(ds: ShardedDataset, opts: LeRobotExportOptions) -> dict[str, Any]:
    from lerobot import __version__ as lerobot_version

    from pipeline.cache import dataset_fingerprint

    n, step = len(ds.episodes), opts.episodes_per_part
    return {
        "format": FORMAT,
        "source": ds.descriptor["source"],
        "dataset_fingerprint": dataset_fingerprint(ds),
        "options": content_options(opts),
        "lerobot": str(lerobot_version),
        "parts": [[first, min(first + step, n) - 1] for first in range(0, n, step)],
    }


def _existing_output(out: Path, plan: dict[str, Any], overwrite: bool) -> bool:
    """True when OUT already holds this export; removes an earlier export of another plan with --overwrite;
    refuses a directory this command did not write."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return False
    try:
        old = load_json(out / MARKER)
    except ValueError:
        raise BadInput(
            f"{out}: exists and holds no {MARKER} (not written by `pipeline export lerobot`); choose another --out"
        ) from None
    if old == plan:
        return True
    if not overwrite:
        raise BadInput(
            f"{out}: holds an export of another dataset or with other options ({out / MARKER}); pass "
            "--overwrite to replace it or choose another --out"
        )
    shutil.rmtree(out)
    return False


def _prepare_work(work: Path, plan: dict[str, Any], overwrite: bool) -> None:
    plan_path = work / PLAN_FILE
    if work.exists():
        try:
            old = load_json(plan_path)
        except ValueError:
            old = None
        if old != plan:
            if old is not None and not overwrite:
                raise BadInput(
                    f"{work}: an unfinished export of another dataset or with other options; pass "
                    "--overwrite to replace it, or rerun that export to finish it"
                )
            shutil.rmtree(work)
    (work / PARTS_DIR).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(plan_path, dumps(plan))


def run_export(opts: LeRobotExportOptions) -> dict[str, Any]:
    """Check the dataset, write the parts that are not complete, merge them into OUT. Returns a summary."""
    _offline()
    quiet_encoders()
    ds = ShardedDataset(opts.dataset, check_index=False)  # check_dataset's verify lists every index problem
    out = Path(opts.out)
    work = work_dir(out)
    with OutputLock.beside(out, f"LeRobot export {out}", "choose another --out"):
        plan = make_plan(ds, opts)
        summary = {
            "out": str(out),
            "repo_id": repo_id(opts),
            "episodes": len(ds.episodes),
            "frames": ds.num_frames,
        }
        if _existing_output(out, plan, opts.overwrite):
            shutil.rmtree(work, ignore_errors=True)
            return {**summary, "written": False}
        layout = check_dataset(ds, opts)
        fresh = not work.exists()
        _prepare_work(work, plan, opts.overwrite)
        parts = [tuple(p) for p in plan["parts"]]
        todo = []
        for i in range(len(parts)):
            if not part_complete(work, i):
                remove_part(work, i)
                todo.append(i)
        try:
            _write_parts(str(ds.root), opts, layout, work, parts, todo)
        except BaseException:
            if fresh and not any(part_complete(work, i) for i in range(len(parts))):
                shutil.rmtree(work, ignore_errors=True)  # nothing kept: nothing left behind
            raise
        _merge(work, out, plan, opts, len(parts))
    return {**summary, "written": True}


def _write_parts(
    dataset: str,
    opts: LeRobotExportOptions,
    layout: Layout,
    work: Path,
    parts: list[tuple[int, int]],
    todo: list[int],
) -> None:
    total = sum(b - a + 1 for a, b in parts)
    bar = tqdm(
        total=total,
        initial=total - sum(parts[i][1] - parts[i][0] + 1 for i in todo),
        desc="export lerobot",
        unit="episode",
        disable=not opts.progress,
    )
    workers = min(opts.workers, len(todo))
    try:
        if workers <= 1:
            for i in todo:
                export_part(dataset, opts, layout, work, i, parts[i], on_episode=lambda _: bar.update(1))
            return
        ctx = get_context("forkserver")
        ctx.set_forkserver_preload(["pipeline.export_lerobot", "lerobot.datasets.lerobot_dataset"])
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            running = {pool.submit(export_part, dataset, opts, layout, work, i, parts[i]) for i in todo}
            while running:
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    try:
                        bar.update(f.result()["episodes"])
                    except BaseException:
                        for other in running:
                            other.cancel()
                        raise
    except BrokenProcessPool as e:
        raise BadInput(f"an export worker died ({e}); rerun the same command to resume") from e
    finally:
        bar.close()


def _merge(work: Path, out: Path, plan: dict[str, Any], opts: LeRobotExportOptions, n_parts: int) -> None:
    """Every part complete: one part is the result as it is; several are merged by lerobot's
    aggregate_datasets. The marker goes in, the result is renamed to OUT, the work directory goes."""
    parts = work / PARTS_DIR
    if n_parts == 1:
        merged = parts / part_name(0)
    else:
        from lerobot.datasets.aggregate import aggregate_datasets

        merged = work / "merged"
        shutil.rmtree(merged, ignore_errors=True)
        roots = [parts / part_name(i) for i in range(n_parts)]
        aggregate_datasets(
            [f"{repo_id(opts)}-{r.name}" for r in roots], repo_id(opts), roots=roots, aggr_root=merged
        )
    atomic_write_bytes(merged / MARKER, dumps(plan))
    if out.exists():
        out.rmdir()  # empty (checked by _existing_output)
    os.replace(merged, out)
    shutil.rmtree(work, ignore_errors=True)
