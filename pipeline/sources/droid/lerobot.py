"""LeRobot-format DROID from a local root, read through lerobot's own dataset API (`LeRobotDataset`).

Layouts: `lerobot/droid_1.0.1` (v3.0: views `observation.images.{exterior_1_left, exterior_2_left,
wrist_left}`, `observation.state` = 7 joints + gripper, sub-keys `observation.state.<part>` and
`action.<part>`) and the `IPEC-COMMUNITY/droid_lerobot` naming (`observation.images.<exterior_image_1_left,
...>`, codebase v2.1).

v2.1 roots: lerobot 0.6 reads only v3.0, so a v2.1 root is first converted by lerobot's own converter
(`lerobot.scripts.convert_dataset_v21_to_v30`, offline: its steps `convert_info`, `convert_tasks`,
`convert_data`, `convert_videos`, `convert_episodes_metadata` read the local root and write a new one; the hub
is only touched by its `convert_dataset` wrapper, which also renames the input in place, so that wrapper is
not used). The v3.0 copy goes to `--lerobot-convert-dir DIR` (required for v2.1; about the input's size:
parquet files are concatenated, videos are stream-copied, nothing is re-encoded) as
`DIR/<root name>-<8 hex of its path>/`, built under a temporary name and renamed when complete, with a
marker recording the source path, the sha256 of its meta/info.json and the lerobot version; a later run
(or another worker/rank) reuses it, a stale one (marker mismatch) is rebuilt. The input root is never
written. Known limit of the converter (`write_episodes`): all episode metadata, per-episode stats
included, goes into one parquet file, refused above 100 MB (not measured for the full ~92 k-episode port);
its failures are reported as a BadEpisode naming the root.

Columns: state = `observation.state.<joint_position|cartesian_position>` + `observation.state.gripper_position`
when present, else `observation.state` (8 = joint_position + gripper, joint space only); action =
`action.<space>` + `action.gripper_position` when present, else `action` (8) for joint_position only.
`--lerobot-state-key/--lerobot-action-key` name a column explicitly. Language: the frame's `task` plus
`language_instruction{,_2,_3}` columns. Success: `/success/` in a `file_path` column when the port has one;
otherwise every episode counts as a success (recorded in the spec notes).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sources.base import BadEpisode, Episode
from pipeline.sources.droid.common import (
    LANGUAGE_KEYS,
    DroidOptions,
    action_parts,
    check_finite,
    finish_episode,
    instructions_for,
    is_success,
    resize_frames,
    state_parts,
)

VIEW_COLUMNS = {
    "exterior_1_left": ("observation.images.exterior_1_left", "observation.images.exterior_image_1_left"),
    "exterior_2_left": ("observation.images.exterior_2_left", "observation.images.exterior_image_2_left"),
    "wrist_left": ("observation.images.wrist_left", "observation.images.wrist_image_left"),
}
REPO_ID = "local/droid"  # LeRobotDataset needs a repo id; with a local root nothing is downloaded
V21 = "v2.1"
CONVERTED_MARKER = "gwm_converted_from.json"  # written into a converted v3.0 copy (see module doc)


def is_lerobot_root(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json of a v3.0 or v2.1 root (other versions are refused)."""
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BadEpisode(str(path), "-", "meta/info.json", f"cannot read ({e})") from None
    version = str(info.get("codebase_version", ""))
    if not (version.startswith("v3") or version == V21):
        raise BadEpisode(
            str(path),
            "-",
            "codebase_version",
            f"{version!r}: lerobot 0.6 reads v3.0, and its converter takes v2.1 only; convert older "
            "roots to v2.1 with an older lerobot first",
        )
    return info


def readable_root(root: Path, opts: DroidOptions) -> Path:
    """The root LeRobotDataset reads: `root` itself when v3.0, else its converted copy (see module doc)."""
    if str(read_info(root)["codebase_version"]).startswith("v3"):
        return root
    if not opts.lerobot_convert_dir:
        raise BadEpisode(
            str(root / "meta" / "info.json"),
            "-",
            "codebase_version",
            "'v2.1': lerobot 0.6 reads v3.0 only; pass --lerobot-convert-dir DIR to write a v3.0 copy "
            "there with lerobot's converter (convert_dataset_v21_to_v30), about the input's size",
        )
    return convert_v21(root, Path(opts.lerobot_convert_dir))


def _conversion_marker(root: Path) -> dict[str, str]:
    from lerobot import __version__ as lerobot_version

    info_sha = hashlib.sha256((root / "meta" / "info.json").read_bytes()).hexdigest()
    return {
        "source": str(root.resolve()),
        "info_sha256": info_sha,
        "lerobot": str(lerobot_version),
        "converter": "lerobot.scripts.convert_dataset_v21_to_v30",
    }


def convert_v21(root: Path, convert_dir: Path) -> Path:
    """Convert a local v2.1 root into `convert_dir` with lerobot's converter steps (offline); reuse a complete
    copy of the same source. Returns the v3.0 root."""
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
                "--lerobot-convert-dir",
                f"exists but has no readable {CONVERTED_MARKER} (not written by this converter); "
                "remove it or choose another --lerobot-convert-dir",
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


def view_columns(root: Path, features: dict[str, Any]) -> dict[str, str]:
    out = {}
    for name, candidates in VIEW_COLUMNS.items():
        col = next((c for c in candidates if c in features), None)
        if col is None:
            raise BadEpisode(
                str(root / "meta" / "info.json"),
                "-",
                candidates[0],
                f"view missing (features: {sorted(k for k in features if 'images' in k)})",
            )
        out[name] = col
    return out


def view_sizes(root: Path, opts: DroidOptions) -> dict[str, tuple[int, int]]:
    features = read_info(root)["features"]
    cols = view_columns(root, features)
    if opts.image_size is not None:
        return dict.fromkeys(cols, opts.image_size)
    return {name: (int(features[c]["shape"][0]), int(features[c]["shape"][1])) for name, c in cols.items()}


def chunk_episodes(root: Path, opts: DroidOptions) -> dict[int, list[int]]:
    """chunk index -> episode indices, from the v3 episode metadata (loaded by lerobot; a v2.1 root is
    converted here, in the planning process, before any worker reads it)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(REPO_ID, root=readable_root(root, opts))
    out: dict[int, list[int]] = {}
    for ep, chunk in zip(meta.episodes["episode_index"], meta.episodes["data/chunk_index"], strict=True):
        out.setdefault(int(chunk), []).append(int(ep))
    return {c: sorted(v) for c, v in sorted(out.items())}


def _columns(
    opts: DroidOptions, features: dict[str, Any], args_state: str | None, args_action: str | None, file: str
) -> tuple[list[str], list[str]]:
    def pick(prefix: str, parts, whole: str, whole_ok: bool, override: str | None) -> list[str]:
        if override:
            if override not in features:
                raise BadEpisode(file, "-", override, "column named by the override is missing")
            return [override]
        subs = [f"{prefix}.{k}" for k, _ in parts]
        if all(s in features for s in subs):
            return subs
        if whole_ok and whole in features and int(np.prod(features[whole]["shape"])) == 8:
            return [whole]
        raise BadEpisode(file, "-", subs[0], f"column missing for this space (features: {sorted(features)})")

    state = pick(
        "observation.state",
        state_parts(opts.state_space),
        "observation.state",
        opts.state_space == "joint",
        args_state,
    )
    action = pick(
        "action",
        action_parts(opts.action_space),
        "action",
        opts.action_space == "joint_position",
        args_action,
    )
    return state, action


def task_text(tasks, task_index: int) -> str:
    """The task string of a task index (meta/tasks.parquet: index = task string, column task_index)."""
    if tasks is None:
        return ""
    hit = tasks.index[np.asarray(tasks["task_index"]) == task_index]
    return str(hit[0]) if len(hit) else ""


def _stack(file: str, ep: str, rows: dict[str, np.ndarray], cols: list[str], T: int) -> np.ndarray:
    parts = []
    for c in cols:
        arr = np.asarray(rows[c], dtype=np.float64).reshape(T, -1)  # [T] or [T, d] -> [T, d]
        check_finite(file, ep, c, arr)
        parts.append(arr.astype(np.float32))
    return np.concatenate(parts, axis=1)  # [T, D]


def chunk_lerobot_episodes(
    opts: DroidOptions,
    root: Path,
    episodes: list[int],
    sizes: dict[str, tuple[int, int]],
    state_key: str | None,
    action_key: str | None,
) -> Iterator[Episode | BadEpisode]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=readable_root(root, opts), episodes=episodes, return_uint8=True)
    file = str(root)
    features = ds.meta.features
    views = view_columns(root, features)
    state_cols, action_cols = _columns(opts, features, state_key, action_key, file)
    table = ds.hf_dataset.with_format("numpy")
    ep_col = np.asarray(table["episode_index"])
    video_keys = set(ds.meta.video_keys)
    has_path = "file_path" in features
    for e in episodes:
        ep = f"episode_{e:06d}"
        rel = np.flatnonzero(ep_col == e)
        if rel.size == 0:
            yield BadEpisode(file, ep, "episode_index", "episode listed in meta/episodes but has no rows")
            continue
        try:
            rows = table[int(rel[0]) : int(rel[-1]) + 1]
            T = rel.size
            if not np.array_equal(np.asarray(rows["frame_index"]), np.arange(T)):
                raise BadEpisode(file, ep, "frame_index", "frames are not contiguous 0..T-1")
            file_path = str(rows["file_path"][0]) if has_path else ""
            success = is_success(file_path) if has_path else True
            if not success and not opts.include_failures:
                continue
            state = _stack(file, ep, rows, state_cols, T)
            action = _stack(file, ep, rows, action_cols, T)
            images = {}
            for name, col in views.items():
                if col in video_keys:
                    frames = np.stack(
                        [ds[int(i)][col].numpy().transpose(1, 2, 0) for i in rel]
                    )  # [T, H, W, 3]
                else:
                    frames = np.asarray(rows[col], dtype=np.uint8)  # [T, H, W, 3]
                if frames.ndim != 4 or frames.shape[-1] != 3:
                    raise BadEpisode(file, ep, col, f"expected [T, H, W, 3] frames, got {list(frames.shape)}")
                images[name] = resize_frames(frames, opts.image_size)
            task_index = int(rows["task_index"][0])
            texts = [task_text(ds.meta.tasks, task_index)]
            for k in LANGUAGE_KEYS:
                if k in rows:
                    texts.append(str(rows[k][0]))
            ids = [str(e)]
            episode = Episode(
                key=ep,
                source_file=file,
                images=images,
                state=state,
                action=action,
                instructions=instructions_for(opts, ids, texts),
                success=success,
                metadata={
                    "episode_index": e,
                    **({"file_path": file_path} if has_path else {}),
                    "columns": {"state": state_cols, "action": action_cols},
                },
            )
            yield from finish_episode(opts, episode, ids)
        except BadEpisode as err:
            yield err
