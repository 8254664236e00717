"""`pipeline ingest droid SRC... [--format rlds|raw|lerobot]`: DROID in every form users hold it.

- rlds:    TFDS shards (`droid-train.tfrecord-NNNNN-of-02048`, `droid_100`); one task per shard file.
- raw:     `<lab>/{success,failure}/<date>/<timestamp>/` folders; one task per date folder, split into groups
           of at most --raw-group-size episodes.
- lerobot: a local LeRobot v3 root (`lerobot/droid_1.0.1` layout), or a v2.1 root
           (`IPEC-COMMUNITY/droid_lerobot`) converted first into --lerobot-convert-dir; one task per data chunk.
Views: exterior_1_left, exterior_2_left -> third_person; wrist_left -> wrist. State/action spaces, the
success filter, language and idle ranges: see common.py. The format is detected from the files
when --format is not given (a SRC with meta/info.json is lerobot, *.tfrecord* files are rlds, folders
with trajectory.h5 are raw).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from pipeline.schema import DatasetSpec
from pipeline.sources.base import BadEpisode, Episode, Source, Task, safe_id
from pipeline.sources.droid import lerobot as droid_lerobot
from pipeline.sources.droid import raw as droid_raw
from pipeline.sources.droid import rlds as droid_rlds
from pipeline.sources.droid.common import (
    VIEWS,
    DroidIngestOptions,
    build_spec,
    episode_path_key,
    is_success,
    options_from_args,
)
from pipeline.sources.lerobot import is_lerobot_root


def detect_format(srcs: list[str]) -> str:
    """rlds | raw | lerobot from the files under SRC; an error when none or several match."""
    found = set()
    for s in srcs:
        p = Path(s)
        if not p.exists():
            raise BadEpisode(s, "-", "-", "input path does not exist")
        if p.is_dir() and is_lerobot_root(p):
            found.add("lerobot")
        elif droid_rlds.is_tfrecord(p) or (p.is_dir() and droid_rlds.find_shards([s])):
            found.add("rlds")
        elif droid_raw.find_episode_dirs([s]):
            found.add("raw")
    if not found:
        raise BadEpisode(
            ", ".join(srcs),
            "-",
            "-",
            "found no DROID input: expected RLDS shards (*.tfrecord*), "
            "raw episode folders (<lab>/<success|failure>/<date>/<timestamp>/trajectory.h5) or a "
            "LeRobot dataset root (meta/info.json)",
        )
    if len(found) > 1:
        raise BadEpisode(
            ", ".join(srcs),
            "-",
            "--format",
            f"found several layouts {sorted(found)}; pass --format rlds|raw|lerobot to choose one",
        )
    return found.pop()


class DroidSource(Source):
    """DROID RLDS shards, raw DROID folders, or a LeRobot-format port."""

    name = "droid"
    options = DroidIngestOptions
    args: DroidIngestOptions

    def __init__(self, args: DroidIngestOptions):
        super().__init__(args)
        self.fmt: str | None = args.format
        self._opts = None

    @property
    def opts(self):
        if self._opts is None:
            if self.fmt is None:
                raise RuntimeError("DroidSource: tasks() must run before the format is known")
            self._opts = options_from_args(self.args, self.fmt)
        return self._opts

    # ---- planning -----------------------------------------------------------------------------------
    def tasks(self, srcs: list[str]) -> list[Task]:
        if self.fmt is None:
            self.fmt = detect_format(srcs)
            self.args.format = self.fmt  # workers rebuild the source from args; keep the detected format
        plan = {"rlds": self._rlds_tasks, "raw": self._raw_tasks, "lerobot": self._lerobot_tasks}[self.fmt]
        return plan(srcs)

    def _rlds_tasks(self, srcs: list[str]) -> list[Task]:
        shards = droid_rlds.find_shards(srcs)
        names = [s.name for s in shards]
        tasks, budget = [], self.opts.limit_episodes or None
        for shard in shards:
            tid = shard.name if names.count(shard.name) == 1 else f"{shard.parent.name}-{shard.name}"
            options = {}
            if budget is not None:
                if budget <= 0:
                    break
                n = droid_rlds.count_records(str(shard))
                options["max_records"] = min(n, budget)
                budget -= n
            tasks.append(Task(f"rlds-{safe_id(tid)}", (str(shard),), options))
        return tasks

    def _raw_tasks(self, srcs: list[str]) -> list[Task]:
        folders = droid_raw.find_episode_dirs(srcs)
        if not self.opts.include_failures:
            folders = [f for f in folders if is_success(str(f.resolve()) + "/")]
        if self.opts.limit_episodes:
            folders = folders[: self.opts.limit_episodes]
        group_size = self.args.raw_group_size
        groups: dict[Path, list[Path]] = {}
        for f in folders:
            groups.setdefault(f.parent, []).append(f)
        tasks = []
        for parent, members in groups.items():
            base = episode_path_key(str((members[0]).resolve())).rsplit("/", 1)[0] or parent.name
            for k in range(0, len(members), group_size):
                chunk = members[k : k + group_size]
                tasks.append(Task(f"raw-{safe_id(base)}-{k // group_size:03d}", tuple(str(m) for m in chunk)))
        ids = [t.task_id for t in tasks]
        if len(set(ids)) != len(ids):  # the same <lab>/<outcome>/<date> under two inputs
            tasks = [Task(f"{t.task_id}-{i:05d}", t.paths) for i, t in enumerate(tasks)]
        return tasks

    def _lerobot_tasks(self, srcs: list[str]) -> list[Task]:
        tasks, budget = [], self.opts.limit_episodes or None
        roots = [Path(s) for s in srcs]
        for r, root in enumerate(roots):
            for chunk, episodes in droid_lerobot.chunk_episodes(root, self.opts).items():
                if budget is not None:
                    if budget <= 0:
                        break
                    episodes = episodes[:budget]
                    budget -= len(episodes)
                prefix = (
                    f"lerobot-{safe_id(root.name)}"
                    if len(roots) == 1
                    else f"lerobot-{r:03d}-{safe_id(root.name)}"
                )
                tasks.append(Task(f"{prefix}-chunk-{chunk:03d}", (str(root),), {"episodes": episodes}))
        return tasks

    def dry_run_report(self, srcs: list[str]) -> str:
        """`pipeline ingest droid --dry-run`: projected dataset and VGGT cache sizes (dryrun.py)."""
        from pipeline.sources.droid.dryrun import dry_run_report

        return dry_run_report(self, srcs, self.args)

    # ---- per task -----------------------------------------------------------------------------------
    def spec(self, task: Task) -> DatasetSpec:
        return build_spec(self.opts, self._output_sizes(task), self.fmt)

    def _sizes(self, task: Task) -> dict[str, tuple[int, int]]:
        if self.opts.image_size is not None and self.fmt != "rlds":
            return dict.fromkeys(VIEWS, self.opts.image_size)
        if self.fmt == "lerobot":
            return droid_lerobot.view_sizes(Path(task.paths[0]), self.opts)
        if self.fmt == "raw":
            return raw_native_sizes(task.paths)
        return self._rlds_native_sizes(task.paths[0])

    def _rlds_native_sizes(self, shard: str) -> dict[str, tuple[int, int]]:
        features = droid_rlds.read_features_json(Path(shard))
        keys = {name: f"steps/observation/{key}" for name, (_, key, _) in VIEWS.items()}
        if all(k in features for k in keys.values()):
            return {name: tuple(features[k]["shape"][:2]) for name, k in keys.items()}
        return droid_rlds.first_image_sizes(shard)

    def _output_sizes(self, task: Task) -> dict[str, tuple[int, int]]:
        if self.opts.image_size is not None:
            return dict.fromkeys(VIEWS, self.opts.image_size)
        return self._sizes(task)

    def episodes(self, task: Task) -> Iterator[Episode | BadEpisode]:
        opts = self.opts
        if self.fmt == "rlds":
            yield from droid_rlds.shard_episodes(
                opts, task.paths[0], self._sizes(task), task.options.get("max_records")
            )
        elif self.fmt == "raw":
            for folder in task.paths:
                try:
                    yield from droid_raw.folder_episodes(opts, Path(folder))
                except BadEpisode as err:
                    yield err
        else:
            yield from droid_lerobot.chunk_lerobot_episodes(
                opts,
                Path(task.paths[0]),
                list(task.options["episodes"]),
                self._output_sizes(task),
                self.args.lerobot_state_key,
                self.args.lerobot_action_key,
            )


def raw_native_sizes(folders: tuple[str, ...]) -> dict[str, tuple[int, int]]:
    """Per-view video resolution (for --image-size native) from the first readable raw episode folder."""
    import av
    import h5py

    first_error: BadEpisode | None = None
    for folder in map(Path, folders):
        traj = folder / "trajectory.h5"
        try:
            uuid, meta = droid_raw.read_metadata(folder)
            with h5py.File(traj, "r") as h5:
                roles = droid_raw.camera_roles(str(traj), uuid or folder.name, h5, meta)
            out = {}
            for name, serial in roles.items():
                with av.open(str(folder / "recordings" / "MP4" / f"{serial}.mp4")) as c:
                    s = c.streams.video[0]
                    out[name] = (int(s.height), int(s.width))
            return out
        except BadEpisode as e:
            first_error = first_error or e
        except (OSError, av.FFmpegError) as e:
            first_error = first_error or BadEpisode(
                str(traj), folder.name, "recordings/MP4", f"unreadable ({e})"
            )
    raise first_error or BadEpisode(str(folders), "-", "-", "no episode folder")
