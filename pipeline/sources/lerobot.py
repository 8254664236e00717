"""`pipeline ingest lerobot ROOT... --out DIR`: any LeRobot dataset on disk (SO-101 recordings from
`lerobot-record`, ports of other datasets), read through lerobot itself, never from the hub.

Versions: v3.0 directly. A v2.1 root is first converted with lerobot's own converter
(`lerobot.scripts.convert_dataset_v21_to_v30`: its steps `convert_info`, `convert_tasks`, `convert_data`,
`convert_videos`, `convert_episodes_metadata` read the local root and write a new one; its `convert_dataset`
wrapper renames the input in place and talks to the hub, so it is not used) into `--convert-dir DIR` as
`DIR/<root name>-<8 hex of its path>/`, built under a temporary name and renamed when complete, with a marker
recording the source path, the sha256 of its meta/info.json and the lerobot version; a later run (or another
worker / rank) reuses it, a stale one is rebuilt. The user's root is never written. Older versions are
refused. `HF_HUB_OFFLINE=1` is set before lerobot is imported: a missing file is an error, not a download.
Files stay inside the root: meta/info.json's `data_path` / `video_path` templates must be relative, without
`..`, and use only lerobot's fields; every data and video file they give for the episodes of meta/episodes
must lie inside the root (lexically: symlinks inside the root are followed, as lerobot's own hub cache lays a
dataset out as links into its blob store). Anything else is refused before a file is opened, naming the key
and the resolved path.

Features -> dataset:
- views: every `observation.images.<key>` (video or image feature) becomes view `<key>`, role from
  `--view-roles key=role,...`; the default role is `wrist` for a key containing "wrist", else
  `third_person`. `--views a,b` keeps a subset. Depth features (`info.is_depth_map`) are skipped
  (`--depth skip`, default) or refused (`--depth error`): the shard format stores RGB views only.
- state / action: `--state-key` (default `observation.state`) and `--action-key` (default `action`), float
  [D] per frame, names from `meta/info.json` (`names` as a list, or a dict of lists such as
  `{"motors": [...]}`; `<key>_<i>` when absent). Values are kept as recorded: for SO-101 (robot types
  `so_follower`, `so101_follower`, `so100_follower`) that is degrees for the five body joints and 0-100 for
  the gripper by default (recorded in spec.notes.units).
- fps and robot type from meta/info.json; the task string of each episode from meta/tasks.parquet
  (`--instruction` replaces it).
- frames: each episode's video is decoded once, sequentially from its first frame (PyAV: one seek to the
  keyframe at or before the episode's `from_timestamp`, then forward), and each row's frame is the decoded
  frame closest to `from_timestamp + timestamp`, within `--tolerance-s` (lerobot's own rule and default,
  1e-4 s), so the shards hold the frames `LeRobotDataset` returns (tests/test_ingest_lerobot.py compares the
  windows). With JPEG shards the frames are encoded as they are decoded (the same encoder the shard writer
  uses), so an episode never holds its decoded video in memory.

Work is split into tasks of `--episodes-per-task` consecutive episodes of one root.

The DROID LeRobot ports (`pipeline ingest droid --format lerobot`, sources/droid/lerobot.py) go through the same
conversion, metadata and frame reader.

Cameras and frame times (docs/format.md): a view `<key>` whose dataset has the features
`observation.cameras.<key>.intrinsics` (float32 [4] = fx, fy, cx, cy at the feature's image size) and / or
`observation.cameras.<key>.extrinsics` (float32 [16] = the 4 x 4 camera-to-world matrix, row-major, OpenCV
axes) stores them as its camera (intrinsics scaled with --image-size); every frame's time is its `timestamp`
column, round(t * 1e9) ns.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import string
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np

from common.contract import ACTION_KEY, IMAGE_PREFIX, STATE_KEY
from common.exitcodes import BadInput
from common.typed_cli import POSITIVE_FLOAT, POSITIVE_INT
from pipeline.cameras import scale_intrinsics, timestamps_problem
from pipeline.options import IngestOptions, not_content
from pipeline.schema import VIEW_ROLES, DatasetSpec, ViewSpec
from pipeline.sources.base import BadEpisode, Camera, Episode, Source, Task, safe_id
from pipeline.sources.images import parse_image_size, resize_frames

REPO_ID = (
    "local/dataset"  # LeRobotDataset wants a repo id; with a local root and offline mode none is fetched
)
V21 = "v2.1"
CONVERTED_MARKER = "gwm_converted_from.json"  # written into a converted v3.0 copy (see module doc)
SO_ROBOTS = ("so_follower", "so101_follower", "so100_follower")
SO_UNITS = "as recorded by lerobot: degrees for the body joints, 0-100 for the gripper (lerobot's default)"
TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s
# the fields lerobot formats meta/info.json's path templates with (v3.0; v2.1, read by its converter)
TEMPLATE_FIELDS = {
    "data_path": {"chunk_index", "file_index", "episode_chunk", "episode_index"},
    "video_path": {"chunk_index", "file_index", "episode_chunk", "episode_index", "video_key"},
}


def _offline() -> None:
    """No hub access from lerobot / huggingface_hub, also when they were imported before (the constant is read
    at import time)."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    import sys

    constants = sys.modules.get("huggingface_hub.constants")
    if constants is not None:
        constants.HF_HUB_OFFLINE = True


# ---------------------------------------------------------------------------------------------------------
# roots, versions, conversion (shared with sources/droid/lerobot.py)


def is_lerobot_root(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json of a v3.0 or v2.1 root (other versions are refused)."""
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise BadEpisode(str(path), "-", "meta/info.json", "missing: not a LeRobot dataset root")
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadEpisode(str(path), "-", "meta/info.json", f"cannot read ({e})") from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise BadEpisode(str(path), "-", "features", "meta/info.json has no 'features' object")
    version = str(info.get("codebase_version", ""))
    if not (version.startswith("v3") or version == V21):
        raise BadEpisode(
            str(path),
            "-",
            "codebase_version",
            f"{version!r}: lerobot 0.6 reads v3.0, and its converter takes v2.1 only; convert older "
            "roots to v2.1 with an older lerobot first",
        )
    check_path_templates(info, path)
    return info


def check_path_templates(info: dict[str, Any], info_path: Path) -> None:
    """`data_path` / `video_path` of meta/info.json: relative templates of lerobot's fields that cannot leave
    the root (no absolute path, no `..`, no attribute or index access in a field)."""
    root = info_path.parent.parent
    for key, fields in TEMPLATE_FIELDS.items():
        template = info.get(key)
        if template is None:  # no videos; or no data_path, which lerobot names when it reads the metadata
            continue
        if not isinstance(template, str) or not template:
            raise BadEpisode(str(info_path), "-", key, f"expected a relative path template, got {template!r}")
        try:
            used = {name for _, name, _, _ in string.Formatter().parse(template) if name is not None}
        except ValueError as e:
            raise BadEpisode(
                str(info_path), "-", key, f"{template!r} is not a format template ({e})"
            ) from None
        if not used <= fields:
            raise BadEpisode(
                str(info_path),
                "-",
                key,
                f"{template!r} uses {sorted(used - fields)}; lerobot's fields: {sorted(fields)}",
            )
        resolved = os.path.normpath(os.path.join(root, template))
        if os.path.isabs(template) or ".." in template.replace("\\", "/").split("/") or "://" in template:
            raise BadEpisode(
                str(info_path),
                "-",
                key,
                f"{template!r} resolves to {resolved}, outside the dataset root {root}; a template must be a "
                "path inside the root (no absolute path, no '..')",
            )


def check_episode_files(root: Path, meta) -> None:
    """Every data and video file that meta/episodes and the path templates name lies inside `root`
    (BadEpisode naming the template key and the resolved path): checked before any of them is opened."""
    info_path = str(Path(root) / "meta" / "info.json")
    episodes = meta.episodes
    columns = set(episodes.column_names)
    wanted = [("data_path", "data", meta.data_path, {})]
    wanted += [("video_path", f"videos/{k}", meta.video_path, {"video_key": k}) for k in meta.video_keys]
    base = os.path.normpath(os.path.abspath(root))
    for key, prefix, template, extra in wanted:
        names = [f"{prefix}/chunk_index", f"{prefix}/file_index"]
        if not set(names) <= columns:  # names no file (a feature never recorded); lerobot errs if it is read
            continue
        files: dict[tuple[int, int], int] = {}  # (chunk, file) -> the first episode that uses it
        for e, chunk, index in zip(
            episodes["episode_index"], episodes[names[0]], episodes[names[1]], strict=True
        ):
            files.setdefault((int(chunk), int(index)), int(e))
        for (chunk, index), e in files.items():
            relative = template.format(chunk_index=chunk, file_index=index, **extra)
            resolved = os.path.normpath(os.path.join(base, relative))
            if os.path.commonpath([base, resolved]) != base:
                raise BadEpisode(
                    info_path,
                    f"episode_{e:06d}",
                    key,
                    f"{template!r} gives {relative!r}, which resolves to {resolved}, outside the dataset root "
                    f"{base}; refusing to open it",
                )


def readable_root(root: Path, convert_dir: str | None, flag: str = "--convert-dir") -> Path:
    """The root lerobot reads: `root` itself when v3.0, else its converted copy (see module doc)."""
    if str(read_info(root)["codebase_version"]).startswith("v3"):
        return Path(root)
    if not convert_dir:
        raise BadEpisode(
            str(Path(root) / "meta" / "info.json"),
            "-",
            "codebase_version",
            f"'v2.1': lerobot 0.6 reads v3.0 only; pass {flag} DIR to write a v3.0 copy there with "
            "lerobot's converter (convert_dataset_v21_to_v30), about the input's size",
        )
    return convert_v21(Path(root), Path(convert_dir), flag)


def _conversion_marker(root: Path) -> dict[str, str]:
    from lerobot import __version__ as lerobot_version

    info_sha = hashlib.sha256((root / "meta" / "info.json").read_bytes()).hexdigest()
    return {
        "source": str(root.resolve()),
        "info_sha256": info_sha,
        "lerobot": str(lerobot_version),
        "converter": "lerobot.scripts.convert_dataset_v21_to_v30",
    }


def convert_v21(root: Path, convert_dir: Path, flag: str = "--convert-dir") -> Path:
    """Convert a local v2.1 root into `convert_dir` with lerobot's converter steps (offline); reuse a complete
    copy of the same source. Returns the v3.0 root."""
    _offline()
    from lerobot.scripts import convert_dataset_v21_to_v30 as conv

    want = _conversion_marker(root)
    target = convert_dir / f"{root.resolve().name}-{hashlib.sha256(want['source'].encode()).hexdigest()[:8]}"
    marker = target / CONVERTED_MARKER
    if target.exists():
        try:
            have = json.loads(marker.read_text())
        except (OSError, json.JSONDecodeError):
            raise BadEpisode(
                str(target),
                "-",
                flag,
                f"exists but has no readable {CONVERTED_MARKER} (not written by this converter); "
                f"remove it or choose another {flag}",
            ) from None
        if have == want:
            return target
        shutil.rmtree(target)  # ours, but of another source state or lerobot version
    convert_dir.mkdir(parents=True, exist_ok=True)
    tmp = convert_dir / f".{target.name}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        conv.validate_local_dataset_version(root)
        data_mb, video_mb = conv.DEFAULT_DATA_FILE_SIZE_IN_MB, conv.DEFAULT_VIDEO_FILE_SIZE_IN_MB
        conv.convert_info(root, tmp, data_mb, video_mb)
        conv.convert_tasks(root, tmp)
        episodes = conv.convert_data(root, tmp, data_mb)
        videos = conv.convert_videos(root, tmp, video_mb)
        conv.convert_episodes_metadata(root, tmp, episodes, videos)
        (tmp / CONVERTED_MARKER).write_text(json.dumps(want, indent=1))
    except BadEpisode:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except Exception as e:  # the converter's own errors (missing jsonl, mismatched counts, bad files)
        shutil.rmtree(tmp, ignore_errors=True)
        raise BadEpisode(str(root), "-", "v2.1->v3.0 conversion", f"lerobot's converter failed: {e!r}") from e
    try:
        os.rename(tmp, target)
    except OSError:
        if not marker.exists():  # not another worker or rank that finished first
            raise
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def open_metadata(root: Path):
    """lerobot's LeRobotDatasetMetadata of a local v3.0 root (offline), its episodes' files checked to lie
    inside the root (`check_episode_files`)."""
    _offline()
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    try:
        meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    except Exception as e:  # missing meta files, unreadable parquet
        raise BadEpisode(str(root), "-", "meta", f"lerobot cannot read the metadata: {e!r}") from e
    check_episode_files(root, meta)
    return meta


def open_rows(root: Path, episodes: list[int]):
    """(LeRobotDataset of `episodes`, its rows as a numpy-formatted table, the episode_index column)."""
    _offline()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        ds = LeRobotDataset(REPO_ID, root=root, episodes=episodes, return_uint8=True)
    except Exception as e:
        raise BadEpisode(str(root), "-", "data", f"lerobot cannot open the episodes {episodes}: {e!r}") from e
    table = ds.hf_dataset.with_format("numpy")
    return ds, table, np.asarray(table["episode_index"])


def task_text(tasks, task_index: int) -> str:
    """The task string of a task index (meta/tasks.parquet: index = task string, column task_index)."""
    if tasks is None:
        return ""
    hit = tasks.index[np.asarray(tasks["task_index"]) == task_index]
    return str(hit[0]) if len(hit) else ""


def episode_rows(table, ep_col: np.ndarray, e: int, file: str) -> dict[str, Any]:
    """The rows of episode `e` (contiguous frame_index 0..T-1) as {column: numpy array}."""
    ep = f"episode_{e:06d}"
    rel = np.flatnonzero(ep_col == e)
    if rel.size == 0:
        raise BadEpisode(file, ep, "episode_index", "episode listed in meta/episodes but has no rows")
    if rel[-1] - rel[0] + 1 != rel.size:
        raise BadEpisode(file, ep, "episode_index", "the episode's rows are not contiguous")
    rows = table[int(rel[0]) : int(rel[-1]) + 1]
    if not np.array_equal(np.asarray(rows["frame_index"]), np.arange(rel.size)):
        raise BadEpisode(file, ep, "frame_index", "frames are not contiguous 0..T-1")
    return rows


def stack_columns(file: str, ep: str, rows: dict[str, Any], cols: list[str], T: int) -> np.ndarray:
    """float32 [T, D]: the columns `cols` of the rows, each [T] or [T, d], concatenated (finite)."""
    parts = []
    for c in cols:
        if c not in rows:
            raise BadEpisode(file, ep, c, "column missing from the data")
        arr = np.asarray(rows[c], dtype=np.float64).reshape(T, -1)  # [T] or [T, d] -> [T, d]
        bad = ~np.isfinite(arr)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise BadEpisode(file, ep, c, f"non-finite value {arr[t, d]} at frame {t}, dim {d}")
        parts.append(arr.astype(np.float32))
    return np.concatenate(parts, axis=1)


def decode_video(
    path: Path,
    query_s: np.ndarray,
    tolerance_s: float,
    convert: Callable[[np.ndarray], Any],
    where: tuple[str, str, str],
) -> list[Any]:
    """`convert(frame)` of the decoded frame closest to each query time (seconds, ascending), decoding the
    file once from the keyframe at or before the first query: lerobot's frame rule (closest frame, strictly
    within `tolerance_s`; the earlier frame on a tie) without holding the decoded frames. `where` = (file,
    episode, key) for errors."""
    import av

    file, ep, key = where
    n = len(query_s)
    out: list[Any] = [None] * n
    dist = np.full(n, np.inf)
    i = 0
    prev: tuple[float, Any] | None = None  # (time, av.VideoFrame)

    def take(j: int, ts: float, frame) -> None:
        dist[j] = abs(query_s[j] - ts)
        out[j] = convert(frame.to_ndarray(format="rgb24"))  # [H, W, 3] uint8

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            container.seek(
                max(0, round(float(query_s[0]) / stream.time_base) - 1),
                backward=True,
                any_frame=False,
                stream=stream,
            )
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                ts = float(frame.pts * stream.time_base)
                while i < n and query_s[i] <= ts:
                    if prev is not None and abs(query_s[i] - prev[0]) <= abs(ts - query_s[i]):
                        take(i, *prev)
                    else:
                        take(i, ts, frame)
                    i += 1
                if i == n:
                    break
                prev = (ts, frame)
            while i < n and prev is not None:  # queries after the last decoded frame
                take(i, *prev)
                i += 1
    except (av.error.FFmpegError, OSError) as e:
        raise BadEpisode(file, ep, key, f"cannot decode {path}: {e}") from None
    if i < n or not (dist < tolerance_s).all():
        j = int(np.argmax(~(dist < tolerance_s)))
        raise BadEpisode(
            file,
            ep,
            key,
            f"no video frame within {tolerance_s} s of frame {j} (t = {query_s[j]:.6f} s in {path.name}; "
            f"closest {dist[j]:.6f} s away); pass --tolerance-s to accept a larger gap",
        )
    return out


# ---------------------------------------------------------------------------------------------------------
# the source


@dataclasses.dataclass
class LeRobotIngestOptions(IngestOptions):
    """Ingest LeRobot datasets (v3.0; v2.1 converted on a copy) from local roots, offline."""

    view_roles: str = ""
    """image key -> role, 'key=role,...' (key as 'front' or 'observation.images.front'; role wrist or
    third_person); keys not listed: wrist when the key contains 'wrist', else third_person"""
    views: str = ""
    """comma list of image keys to ingest (default: every RGB image / video feature)"""
    depth: Literal["skip", "error"] = "skip"
    """depth image features: skip them, or refuse the dataset (the shards store RGB views only)"""
    state_key: str = STATE_KEY
    """feature holding the state vector"""
    action_key: str = ACTION_KEY
    """feature holding the action vector"""
    image_size: str = "native"
    """resize every view to HxW (INTER_AREA), or native"""
    instruction: str | None = None
    """task string for every episode (default: each episode's task from meta/tasks.parquet)"""
    tolerance_s: POSITIVE_FLOAT = TOLERANCE_S
    """largest gap between a row's timestamp and its video frame (lerobot's tolerance_s)"""
    episodes_per_task: POSITIVE_INT = 16
    """consecutive episodes per unit of work (workers and ranks split the tasks)"""
    convert_dir: str | None = not_content(None)
    """where v2.1 roots get their v3.0 copy (lerobot's converter; required for v2.1, about the input's size)"""


def image_keys(info: dict[str, Any]) -> tuple[list[str], list[str]]:
    """(RGB image/video feature keys, depth ones) in meta/info.json order."""
    rgb, depth = [], []
    for key, ft in info["features"].items():
        if not key.startswith(IMAGE_PREFIX) or ft.get("dtype") not in ("image", "video"):
            continue
        infos = [ft.get("info") or {}, ft.get("video_info") or {}]
        is_depth = any(i.get("is_depth_map") or i.get("video.is_depth_map") for i in infos)
        (depth if is_depth else rgb).append(key)
    return rgb, depth


def feature_names(info: dict[str, Any], key: str) -> tuple[str, ...]:
    """Per-dimension names of a vector feature (a list, or a dict of lists, else `<key>_<i>`)."""
    ft = info["features"][key]
    dim = int(np.prod(ft.get("shape") or [1]))
    names = ft.get("names")
    if isinstance(names, dict):
        names = [n for part in names.values() for n in (part if isinstance(part, list) else [part])]
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        return tuple(names)
    return tuple(f"{key}_{i}" for i in range(dim))


def _short(key: str) -> str:
    return key[len(IMAGE_PREFIX) :] if key.startswith(IMAGE_PREFIX) else key


class LeRobotSource(Source):
    name = "lerobot"
    options = LeRobotIngestOptions
    args: LeRobotIngestOptions

    def __init__(self, args: LeRobotIngestOptions):
        super().__init__(args)
        self.size = parse_image_size(args.image_size)
        self.roles: dict[str, str] = {}
        for item in filter(None, (s.strip() for s in args.view_roles.split(","))):
            key, sep, role = item.partition("=")
            if not sep or role.strip() not in VIEW_ROLES:
                raise BadInput(f"--view-roles: expected key=role with role in {VIEW_ROLES}, got {item!r}")
            self.roles[_short(key.strip())] = role.strip()
        self.wanted = [_short(k.strip()) for k in args.views.split(",") if k.strip()]

    # -- planning

    def tasks(self, srcs: list[str]) -> list[Task]:
        roots = [Path(s) for s in srcs]
        out = []
        for r, root in enumerate(roots):
            info = read_info(root)
            self._views(root, info)  # option errors before any work starts
            meta = open_metadata(readable_root(root, self.args.convert_dir))
            episodes = sorted(int(e) for e in meta.episodes["episode_index"])
            n = self.args.episodes_per_task
            prefix = safe_id(root.resolve().name) if len(roots) == 1 else f"{r:03d}-{safe_id(root.name)}"
            for start in range(0, len(episodes), n):
                group = episodes[start : start + n]
                out.append(
                    Task(
                        f"lerobot-{prefix}-{group[0]:06d}-{group[-1]:06d}",
                        (str(root),),
                        {"episodes": group, "prefix": prefix},
                    )
                )
        return out

    def _views(self, root: Path, info: dict[str, Any]) -> dict[str, str]:
        """view name -> feature key, after --views / --depth / --view-roles are checked against the features."""
        file = str(root / "meta" / "info.json")
        rgb, depth = image_keys(info)
        if depth and self.args.depth == "error":
            raise BadEpisode(
                file, "-", depth[0], f"depth features {depth} (--depth error); the shards store RGB"
            )
        present = {_short(k): k for k in rgb}
        for name in [*self.wanted, *self.roles]:
            if name not in present:
                what = (
                    "a depth feature (skipped: --depth skip)" if IMAGE_PREFIX + name in depth else "missing"
                )
                raise BadEpisode(
                    file, "-", IMAGE_PREFIX + name, f"image feature {what}; image features: {sorted(present)}"
                )
        chosen = {n: present[n] for n in (self.wanted or list(present))}
        if not chosen:
            raise BadEpisode(file, "-", IMAGE_PREFIX + "*", "no RGB image or video features")
        for key in (self.args.state_key, self.args.action_key):
            if key not in info["features"]:
                raise BadEpisode(
                    file,
                    "-",
                    key,
                    f"feature missing; non-image features: "
                    f"{sorted(k for k in info['features'] if not k.startswith(IMAGE_PREFIX))}",
                )
        return chosen

    def role(self, name: str) -> str:
        return self.roles.get(name, "wrist" if "wrist" in name.lower() else "third_person")

    def spec(self, task: Task) -> DatasetSpec:
        root = Path(task.paths[0])
        info = read_info(root)
        chosen = self._views(root, info)
        views = []
        for name, key in chosen.items():
            h, w = self.size or image_size(info["features"][key])
            has = camera_features(info["features"], name)
            views.append(
                ViewSpec(
                    name=name,
                    role=self.role(name),
                    height=h,
                    width=w,
                    intrinsics="intrinsics" in has,
                    extrinsics="extrinsics" in has,
                )
            )
        robot = str(info.get("robot_type") or "unknown")
        notes: dict[str, Any] = {
            "view_keys": chosen,
            "state_key": self.args.state_key,
            "action_key": self.args.action_key,
            "frames": f"closest video frame within {self.args.tolerance_s} s (lerobot's rule)",
        }
        if robot in SO_ROBOTS:
            notes["units"] = SO_UNITS
        return DatasetSpec(
            source="lerobot",
            fps=float(info["fps"]),
            robot_type=robot,
            views=tuple(views),
            state_names=feature_names(info, self.args.state_key),
            action_names=feature_names(info, self.args.action_key),
            notes=notes,
            timestamps=True,
        )

    # -- conversion

    def episodes(self, task: Task) -> Iterator[Episode | BadEpisode]:
        from pipeline.shards import encode_image

        root = Path(task.paths[0])
        file = str(root)
        spec = self.spec(task)
        views: dict[str, str] = spec.notes["view_keys"]  # view name -> feature key
        readable = readable_root(root, self.args.convert_dir)
        ds, table, ep_col = open_rows(readable, task.options["episodes"])
        video_keys = set(ds.meta.video_keys)
        jpeg = self.args.image_encoding == "jpeg"

        def convert(frame: np.ndarray, view: str) -> Any:
            v = spec.view(view)
            frame = resize_frames(frame[None], (v.height, v.width))[0]
            return encode_image(frame, "jpeg", self.args.jpeg_quality) if jpeg else frame

        for e in task.options["episodes"]:
            ep = f"episode_{e:06d}"
            try:
                rows = episode_rows(table, ep_col, e, file)
                T = len(rows["frame_index"])
                state = stack_columns(file, ep, rows, [self.args.state_key], T)
                action = stack_columns(file, ep, rows, [self.args.action_key], T)
                images: dict[str, Any] = {}
                for name, key in views.items():
                    if key in video_keys:
                        start = float(ds.meta.episodes[e][f"videos/{key}/from_timestamp"])
                        query = start + np.asarray(rows["timestamp"], dtype=np.float64)
                        frames = decode_video(
                            readable / ds.meta.get_video_file_path(e, key),
                            query,
                            self.args.tolerance_s,
                            lambda f, name=name: convert(f, name),
                            (file, ep, key),
                        )
                    else:
                        arr = np.asarray(rows[key], dtype=np.uint8)  # [T, H, W, 3]
                        if arr.ndim != 4 or arr.shape[-1] != 3:
                            raise BadEpisode(
                                file, ep, key, f"expected [T, H, W, 3] frames, got {list(arr.shape)}"
                            )
                        frames = [convert(f, name) for f in arr]
                    images[name] = frames if jpeg else np.stack(frames)
                task_index = int(rows["task_index"][0])
                text = self.args.instruction or task_text(ds.meta.tasks, task_index)
                yield Episode(
                    key=f"{task.options['prefix']}/{ep}",
                    source_file=file,
                    images=images,
                    state=state,
                    action=action,
                    instructions=[text] if text else [],
                    success=True,
                    metadata={"episode_index": e, "task_index": task_index},
                    timestamps_ns=frame_times(file, ep, rows, T),
                    cameras=episode_cameras(file, ep, rows, T, spec, ds.meta.features, views),
                )
            except BadEpisode as err:
                yield err


# ---------------------------------------------------------------------------------------------------------
# cameras and frame times (docs/format.md "Cameras", "Frame times")

CAMERA_PREFIX = "observation.cameras."  # observation.cameras.<view>.intrinsics [4] / .extrinsics [16]
CAMERA_SHAPES = {"intrinsics": (4,), "extrinsics": (16,)}


def image_size(ft: dict[str, Any]) -> tuple[int, int]:
    """(height, width) of an image / video feature (shape [H, W, C], or [C, H, W] when names start "channels")."""
    shape, names = ft["shape"], ft.get("names") or []
    if list(names)[:1] == ["channels"]:
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


def camera_features(features: dict[str, Any], view: str) -> dict[str, str]:
    """part ("intrinsics" | "extrinsics") -> the feature key holding it, for the camera parts of `view` the
    dataset has."""
    return {
        part: f"{CAMERA_PREFIX}{view}.{part}"
        for part in CAMERA_SHAPES
        if f"{CAMERA_PREFIX}{view}.{part}" in features
    }


def frame_times(file: str, ep: str, rows: dict[str, Any], T: int) -> np.ndarray:
    """int64 [T] ns of the rows' `timestamp` (seconds from the episode start), strictly increasing."""
    seconds = np.asarray(rows["timestamp"], dtype=np.float64).reshape(-1)  # [T]
    if seconds.shape != (T,) or not np.isfinite(seconds).all():
        raise BadEpisode(file, ep, "timestamp", f"expected {T} finite times, got {seconds.tolist()[:8]}")
    times = np.rint(seconds * 1e9).astype(np.int64)
    problem = timestamps_problem(times, T)
    if problem:
        raise BadEpisode(file, ep, "timestamp", problem)
    return times


def episode_cameras(
    file: str,
    ep: str,
    rows: dict[str, Any],
    T: int,
    spec: DatasetSpec,
    features: dict[str, Any],
    views: dict[str, str],
) -> dict[str, Camera]:
    """view -> Camera of the episode's rows, for the views with camera features; intrinsics at the image
    feature's size are scaled to the stored size. `views`: view name -> image feature key."""
    out = {}
    for name, image_key in views.items():
        parts = {}
        for part, key in camera_features(features, name).items():
            if key not in rows:
                raise BadEpisode(file, ep, key, "column missing from the data")
            arr = np.asarray(rows[key], dtype=np.float64)
            if arr.shape != (T, *CAMERA_SHAPES[part]):
                raise BadEpisode(
                    file, ep, key, f"expected [{T}, {CAMERA_SHAPES[part][0]}], got {list(arr.shape)}"
                )
            parts[part] = arr
        if not parts:
            continue
        intrinsics = parts.get("intrinsics")
        if intrinsics is not None:
            v = spec.view(name)
            intrinsics = scale_intrinsics(intrinsics, image_size(features[image_key]), (v.height, v.width))
        extrinsics = parts.get("extrinsics")
        out[name] = Camera(
            intrinsics=intrinsics, extrinsics=None if extrinsics is None else extrinsics.reshape(T, 4, 4)
        )
    return out
