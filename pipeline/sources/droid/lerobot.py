"""LeRobot-format DROID from a local root, read through lerobot's own dataset API (`LeRobotDataset`).

Layouts: `lerobot/droid_1.0.1` (v3.0: views `observation.images.{exterior_1_left, exterior_2_left,
wrist_left}`, `observation.state` = 7 joints + gripper, sub-keys `observation.state.<part>` and
`action.<part>`) and the `IPEC-COMMUNITY/droid_lerobot` naming (`observation.images.<exterior_image_1_left,
...>`, codebase v2.1).

v2.1 roots are converted first into `--lerobot-convert-dir DIR` by lerobot's own converter on a copy (never in
place); the conversion, the metadata, the rows and the sequential video decoding are the generic LeRobot
reader's (sources/lerobot.py, `pipeline ingest lerobot`), so both commands read a LeRobot root the same way.

Columns: state = `observation.state.<joint_position|cartesian_position>` + `observation.state.gripper_position`
when present, else `observation.state` (8 = joint_position + gripper, joint space only); action =
`action.<space>` + `action.gripper_position` when present, else `action` (8) for joint_position only.
`--lerobot-state-key/--lerobot-action-key` name a column explicitly. Language: the frame's `task` plus
`language_instruction{,_2,_3}` columns. Success: `/success/` in a `file_path` column when the port has one;
otherwise every episode counts as a success (recorded in the spec notes).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sources import lerobot
from pipeline.sources.base import BadEpisode, Episode
from pipeline.sources.droid.common import (
    LANGUAGE_KEYS,
    DroidOptions,
    action_parts,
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
FLAG = "--lerobot-convert-dir"


def readable_root(root: Path, opts: DroidOptions) -> Path:
    """The root LeRobotDataset reads: `root` itself when v3.0, else its converted copy (sources/lerobot.py)."""
    return lerobot.readable_root(root, opts.lerobot_convert_dir, FLAG)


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
    features = lerobot.read_info(root)["features"]
    cols = view_columns(root, features)
    if opts.image_size is not None:
        return dict.fromkeys(cols, opts.image_size)
    return {name: (int(features[c]["shape"][0]), int(features[c]["shape"][1])) for name, c in cols.items()}


def chunk_episodes(root: Path, opts: DroidOptions) -> dict[int, list[int]]:
    """chunk index -> episode indices, from the v3 episode metadata (loaded by lerobot; a v2.1 root is
    converted here, in the planning process, before any worker reads it)."""
    meta = lerobot.open_metadata(readable_root(root, opts))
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


def chunk_lerobot_episodes(
    opts: DroidOptions,
    root: Path,
    episodes: list[int],
    sizes: dict[str, tuple[int, int]],
    state_key: str | None,
    action_key: str | None,
) -> Iterator[Episode | BadEpisode]:
    readable = readable_root(root, opts)
    ds, table, ep_col = lerobot.open_rows(readable, episodes)
    file = str(root)
    features = ds.meta.features
    views = view_columns(root, features)
    state_cols, action_cols = _columns(opts, features, state_key, action_key, file)
    video_keys = set(ds.meta.video_keys)
    has_path = "file_path" in features
    for e in episodes:
        ep = f"episode_{e:06d}"
        try:
            rows = lerobot.episode_rows(table, ep_col, e, file)
            T = len(rows["frame_index"])
            file_path = str(rows["file_path"][0]) if has_path else ""
            success = is_success(file_path) if has_path else True
            if not success and not opts.include_failures:
                continue
            state = lerobot.stack_columns(file, ep, rows, state_cols, T)
            action = lerobot.stack_columns(file, ep, rows, action_cols, T)
            images = {}
            for name, col in views.items():
                if col in video_keys:  # decoded once, sequentially (sources/lerobot.py)
                    start = float(ds.meta.episodes[e][f"videos/{col}/from_timestamp"])
                    query = start + np.asarray(rows["timestamp"], dtype=np.float64)
                    frames = np.stack(
                        lerobot.decode_video(
                            readable / ds.meta.get_video_file_path(e, col),
                            query,
                            lerobot.TOLERANCE_S,
                            lambda f: f,
                            (file, ep, col),
                        )
                    )  # [T, H, W, 3]
                else:
                    frames = np.asarray(rows[col], dtype=np.uint8)  # [T, H, W, 3]
                if frames.ndim != 4 or frames.shape[-1] != 3:
                    raise BadEpisode(file, ep, col, f"expected [T, H, W, 3] frames, got {list(frames.shape)}")
                images[name] = resize_frames(frames, opts.image_size)
            task_index = int(rows["task_index"][0])
            texts = [lerobot.task_text(ds.meta.tasks, task_index)]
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
                timestamps_ns=lerobot.frame_times(file, ep, rows, T),
            )
            yield from finish_episode(opts, episode, ids)
        except BadEpisode as err:
            yield err
