"""The ingest driver: tasks -> whole-episode shards -> merged dataset directory.

Work is planned as the source's deterministic task list. Task i belongs to rank i % WORLD_SIZE (RANK /
WORLD_SIZE from torchrun, or SLURM_PROCID / SLURM_NTASKS) and runs in one of --workers processes; with
`--executor ray` one driver submits every task to a Ray cluster instead (pipeline.executors). A task
writes its shards under temporary names, renames each into place when it is complete, and finally writes
its sidecar `shards/<task>.task.json` (episodes, shard checksums, partial statistics). A task whose sidecar
exists and whose shards match their checksums is complete and is skipped on rerun; anything else of that
task is removed and redone, which gives the same bytes. When every planned task is complete the sidecars
are merged (in plan order) into the dataset files; `dataset.json` is written last.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import threading
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common.contract import ACTION_KEY, STATE_KEY
from common.ranks import distributed_rank
from pipeline import SCHEMA_VERSION, stats
from pipeline.fsutil import (
    SHARD_NAME,
    TMP_SUFFIX,
    OutputLock,
    atomic_write_bytes,
    member,
    read_sidecar,
    recorded_file_intact,
)
from pipeline.options import IngestOptions, content_options
from pipeline.schema import (
    DESCRIPTOR_FILE,
    EPISODES_FILE,
    MANIFEST_FILE,
    REPORT_FILE,
    SHARD_DIR,
    STATS_FILE,
    DatasetSpec,
    FormatError,
    dumps,
    load_json,
)
from pipeline.shards import ShardWriter, sha256_file
from pipeline.sources import get_source_class
from pipeline.sources.base import BadEpisode, Episode, Task, check_episode, declare_features

PLAN_FILE = "plan.json"
FORMAT_NAME = "gwm-vla-shards"
TASK_ID = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")  # pipeline.sources.base.Task: filename-safe


class IngestError(RuntimeError):
    """Ingest stopped; the message names the file, episode and key where known."""


def sidecar_path(out: Path, task_id: str) -> Path:
    return out / SHARD_DIR / f"{task_id}.task.json"


def task_complete(out: Path, task_id: str, verify: bool = True) -> bool:
    """True when the task's sidecar exists and every shard it lists matches size and sha256."""
    path = sidecar_path(out, task_id)
    side = read_sidecar(path)
    return side is not None and all(
        recorded_file_intact(
            str(out),
            row.get("file"),
            SHARD_NAME,
            f"{path} shards[].file",
            row["sha256"],
            row["bytes"],
            verify,
        )
        for row in side["shards"]
    )


def _task_files(out: Path, task_id: str, temporaries_only: bool = False) -> list[Path]:
    """Files that belong to one task: `<task>-NNN.gwms`, `<task>.task.json` and their temporaries."""
    shard = re.compile(rf"^\.?{re.escape(task_id)}-\d{{3}}\.gwms(\.\d+)?({re.escape(TMP_SUFFIX)})?$")
    side = re.compile(rf"^\.?{re.escape(task_id)}\.task\.json(\.\d+{re.escape(TMP_SUFFIX)})?$")
    files = [p for p in (out / SHARD_DIR).iterdir() if shard.match(p.name) or side.match(p.name)]
    if temporaries_only:
        files = [p for p in files if p.name.endswith(TMP_SUFFIX)]
    return sorted(files)


def remove_task_files(out: Path, task_id: str) -> None:
    """Remove every file of a task (final shards, temporaries, sidecar) before redoing it."""
    for p in _task_files(out, task_id):
        p.unlink(missing_ok=True)


def _check_jpeg_bytes(ep: Episode, view: str, frames: list) -> None:
    for t, data in enumerate(frames):
        if not isinstance(data, bytes | bytearray):
            raise BadEpisode(
                ep.source_file, ep.key, f"images.{view}", f"frame {t} is {type(data).__name__}, not bytes"
            )
        if data[:2] != b"\xff\xd8" or data[-2:] != b"\xff\xd9":
            raise BadEpisode(ep.source_file, ep.key, f"images.{view}", f"frame {t} is not a complete JPEG")


_SOURCE_CACHE: dict[tuple[str, str], Any] = {}


def _source_for(source_name: str, args: IngestOptions):
    """One source instance per (format, options) per process, so expensive state (a simulator, a decoder)
    is built once per worker rather than once per task."""
    key = (source_name, repr(args))
    if key not in _SOURCE_CACHE:
        _SOURCE_CACHE.clear()
        _SOURCE_CACHE[key] = get_source_class(source_name)(args)
    return _SOURCE_CACHE[key]


def process_task(source_name: str, args: IngestOptions, task: Task, out: Path) -> dict[str, Any]:
    """Convert one task; returns its sidecar (also written to disk). Runs inside a worker process."""
    source = _source_for(source_name, args)
    shard_dir = out / SHARD_DIR
    max_bytes = int(args.max_shard_mb * 1024 * 1024)
    encoding, quality = args.image_encoding, args.jpeg_quality
    shards: list[dict[str, Any]] = []
    episodes: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    states, actions = [], []
    writer: ShardWriter | None = None
    spec: DatasetSpec | None = None

    def bad(err: BadEpisode) -> None:
        if not args.skip_bad:
            raise err
        skipped.append(err.to_json())

    def finish_shard() -> None:
        nonlocal writer
        footer = writer.close()
        final = shard_dir / f"{task.task_id}-{len(shards):03d}.gwms"
        os.replace(writer.path, final)
        shards.append(
            {
                "file": f"{SHARD_DIR}/{final.name}",
                "episodes": len(footer["episodes"]),
                "frames": sum(e["length"] for e in footer["episodes"]),
                "bytes": final.stat().st_size,
                "sha256": sha256_file(final),
            }
        )
        writer = None

    items = None
    try:
        try:
            spec = source.spec(task)
            items = source.episodes(task)
            for item in items:
                if isinstance(item, BadEpisode):
                    bad(item)
                    continue
                # the task's first good episode declares its optional features (frame times, cameras)
                item_spec = spec if episodes else declare_features(spec, item)
                try:
                    check_episode(item, item_spec)
                    for v in spec.views:
                        if not isinstance(item.images[v.name], np.ndarray):
                            _check_jpeg_bytes(item, v.name, item.images[v.name])
                except BadEpisode as err:
                    bad(err)
                    continue
                spec = item_spec
                if writer is None:
                    tmp = shard_dir / f".{task.task_id}-{len(shards):03d}.gwms{TMP_SUFFIX}"
                    writer = ShardWriter(
                        tmp,
                        [v.name for v in spec.views],
                        encoding,
                        quality,
                        depth_views=[v.name for v in spec.views if v.depth],
                        intrinsics_views=[v.name for v in spec.views if v.intrinsics],
                        extrinsics_views=[v.name for v in spec.views if v.extrinsics],
                        timestamps=spec.timestamps,
                    )
                writer.add_episode(
                    item.key,
                    item.images,
                    item.state,
                    item.action,
                    item.depth,
                    item.timestamps_ns,
                    item.cameras,
                )
                episodes.append(
                    {
                        "key": item.key,
                        "shard": f"{SHARD_DIR}/{task.task_id}-{len(shards):03d}.gwms",
                        "position": len(writer.episodes) - 1,
                        "length": item.length,
                        "instructions": list(item.instructions),
                        "task": item.instructions[0] if item.instructions else "",
                        "success": bool(item.success),
                        "source_file": item.source_file,
                        "metadata": item.metadata,
                    }
                )
                states.append(item.state)
                actions.append(item.action)
                if writer.nbytes >= max_bytes:
                    finish_shard()
        except BadEpisode as err:  # the whole input file is unreadable
            if not args.skip_bad:
                raise
            skipped.append(err.to_json())
        if writer is not None:
            finish_shard()
    except BaseException:
        if writer is not None:
            writer.abort()
        if hasattr(items, "close"):
            items.close()  # a source generator stopped mid-file closes its input now (an open h5py file)
        remove_task_files(out, task.task_id)
        raise
    side = {
        "schema_version": SCHEMA_VERSION,
        "task_id": task.task_id,
        "paths": list(task.paths),
        "spec": spec.to_json() if spec is not None and episodes else None,
        "shards": shards,
        "episodes": episodes,
        "skipped": skipped,
        "stats": {
            STATE_KEY: stats.summarize(np.concatenate(states)) if states else None,
            ACTION_KEY: stats.summarize(np.concatenate(actions)) if actions else None,
        },
    }
    atomic_write_bytes(sidecar_path(out, task.task_id), dumps(side, compact=True))
    return {
        "task_id": task.task_id,
        "episodes": len(episodes),
        "skipped": len(skipped),
        "frames": sum(e["length"] for e in episodes),
    }


def _prepare_out(out: Path, plan: dict[str, Any], overwrite: bool) -> None:
    plan_path = out / PLAN_FILE
    if out.exists() and any(out.iterdir()):
        if not plan_path.exists():
            raise IngestError(f"{out}: exists, is not empty and holds no {PLAN_FILE}; choose an empty --out")
        old = load_json(plan_path)
        if old != plan:
            if not overwrite:
                raise IngestError(
                    f"{out}: was written by another ingest (different inputs or options); "
                    "pass --overwrite to replace it or choose another --out"
                )
            shutil.rmtree(out)
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(plan_path, dumps(plan))


def run_ingest(source_name: str, srcs: list[str], args: IngestOptions) -> dict[str, Any]:
    """Plan, convert this rank's tasks, and merge when every task is complete. Returns a small summary."""
    out = Path(args.out)
    source = get_source_class(source_name)(args)
    tasks = source.tasks([str(s) for s in srcs])
    if not tasks:
        raise IngestError(f"no input found in {srcs}")
    ids = [t.task_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise IngestError(f"source {source_name!r} produced duplicate task ids")
    plan = {
        "schema_version": SCHEMA_VERSION,
        "source": source_name,
        "options": content_options(args),
        "tasks": [{"task_id": t.task_id, "paths": list(t.paths)} for t in tasks],
    }
    # Ray: one driver, whatever RANK/WORLD_SIZE or SLURM_* say (a second one on this output stops at the lock)
    rank, world = distributed_rank() if args.executor == "local" else (0, 1)
    with OutputLock.beside(out, f"ingest output {out}", "choose another --out", rank, world):
        fresh = not out.exists() or not any(out.iterdir())  # this call creates the output directory
        if rank == 0 or not (out / PLAN_FILE).exists():
            _prepare_out(out, plan, args.overwrite)
        elif load_json(out / PLAN_FILE) != plan:
            raise IngestError(f"{out}/{PLAN_FILE}: rank {rank} planned different tasks than rank 0")
        try:
            return _convert_and_merge(source_name, args, tasks, out, rank, world)
        except BaseException:
            if world == 1 and not any(sidecar_path(out, t.task_id).exists() for t in tasks):
                _remove_unfinished_output(
                    out, tasks, fresh
                )  # nothing completed: leave nothing that blocks a rerun
            raise


def _remove_unfinished_output(out: Path, tasks: list[Task], fresh: bool) -> None:
    """After a run that completed no task: its temporaries, plan.json and the empty shards/ go (the whole
    directory when this run created it), so the corrected command starts clean without --overwrite."""
    for t in tasks:
        remove_task_files(out, t.task_id)
    if fresh:
        shutil.rmtree(out, ignore_errors=True)
        return
    (out / PLAN_FILE).unlink(missing_ok=True)
    shard_dir = out / SHARD_DIR
    if shard_dir.is_dir() and not any(shard_dir.iterdir()):
        shard_dir.rmdir()


def worker_context(source_name: str):
    """forkserver with the source's modules preloaded: the interpreter start-up and the imports (h5py, cv2,
    torch for some sources) are paid once by the server, not once per worker; each worker is a fork of a
    process that started no threads (fork-safe, unlike forking the driver)."""
    from pipeline.sources import SOURCES

    ctx = get_context("forkserver")
    ctx.set_forkserver_preload(["pipeline.ingest", SOURCES[source_name].split(":")[0]])
    return ctx


def _convert_and_merge(
    source_name: str, args: IngestOptions, tasks: list[Task], out: Path, rank: int, world: int
) -> dict[str, Any]:
    """This rank's share of the tasks (resuming complete ones), then the merge when every task is complete."""
    mine = [t for i, t in enumerate(tasks) if i % world == rank]
    todo = []
    for t in mine:
        # Temporaries of this rank's tasks are leftovers of a killed run: remove them.
        for p in _task_files(out, t.task_id, temporaries_only=True):
            p.unlink()
        if task_complete(out, t.task_id):
            continue
        remove_task_files(out, t.task_id)
        todo.append(t)
    bar = tqdm(
        total=len(mine),
        initial=len(mine) - len(todo),
        desc=f"ingest {source_name}",
        unit="task",
        disable=not args.progress,
    )
    frames, in_driver = 0, 0

    def finished(summary: dict[str, Any]) -> None:
        nonlocal frames, in_driver
        frames += summary["frames"]
        in_driver += summary["in_driver"]
        bar.update(1)
        bar.set_postfix(frames=frames)

    workers = min(args.workers, len(todo))  # a worker without a task would only pay its start-up
    try:
        if args.executor == "ray":
            from pipeline.executors import ExecutorError, ray_ingest

            try:
                frames = ray_ingest(process_task, remove_task_files, source_name, args, todo, out, bar)
            except ExecutorError as e:
                raise IngestError(str(e)) from e
        elif workers <= 1:
            for t in todo:
                finished({**process_task(source_name, args, t, out), "in_driver": 1})
        else:
            _pool_with_driver(source_name, args, todo, out, workers, finished)
    except BrokenProcessPool as e:
        raise IngestError(f"an ingest worker died ({e}); rerun the same command to resume") from e
    finally:
        bar.close()
    done = {"tasks_in_driver": in_driver}  # of this call's tasks, those the driver ran itself
    if all(task_complete(out, t.task_id, verify=False) for t in tasks):
        return {**merge_dataset(out), **done}
    return {"merged": False, "rank": rank, "world_size": world, "tasks_done": len(mine), **done}


def _pool_with_driver(
    source_name: str, args: IngestOptions, todo: list[Task], out: Path, workers: int, finished: Any
) -> None:
    """`todo` on a pool of `workers` processes, and on the driver while the pool starts.

    A pool worker's start-up (the forkserver's imports, then the fork) can take longer than a small input's
    whole conversion; until the pool has finished its first task the driver converts tasks itself, taking them
    from the other end of the list, so `--workers N` is never much slower than `--workers 1`. A feeder thread
    owns the pool and keeps every worker busy (one task queued ahead); `finished(summary)` runs on this thread.
    The first error (a task's, or a dead worker's BrokenProcessPool) stops both and is raised once the running
    tasks end."""
    tasks = deque(todo)
    lock = threading.Lock()
    pool_up, stop = threading.Event(), threading.Event()
    results: queue.Queue[tuple[str, Any]] = queue.Queue()

    def take(front: bool) -> Task | None:
        with lock:
            if stop.is_set() or not tasks:
                return None
            return tasks.popleft() if front else tasks.pop()

    def feed() -> None:
        try:
            with ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(source_name)) as pool:
                running: set[Any] = set()
                try:
                    while True:
                        while len(running) <= workers and (t := take(front=True)) is not None:
                            try:
                                running.add(pool.submit(process_task, source_name, args, t, out))
                            except (OSError, EOFError) as e:  # the forkserver died while starting a worker
                                raise BrokenProcessPool(f"could not start a worker: {e!r}") from e
                        if not running:
                            break
                        done, running = wait(running, return_when=FIRST_COMPLETED)
                        for f in done:
                            results.put(("done", {**f.result(), "in_driver": 0}))
                            pool_up.set()
                except BaseException:
                    stop.set()  # at once: neither the pool nor the driver starts another task
                    raise
        except BaseException as e:  # handed to the driver thread, which raises it
            results.put(("error", e))
        finally:
            results.put(("end", None))

    def handle(kind: str, value: Any) -> bool:
        if kind == "error":
            raise value
        if kind == "done":
            finished(value)
        return kind == "end"

    feeder = threading.Thread(target=feed, name="ingest-pool-feeder", daemon=True)
    feeder.start()
    try:
        while not pool_up.is_set() and (t := take(front=False)) is not None:
            finished({**process_task(source_name, args, t, out), "in_driver": 1})
            while not results.empty():
                if handle(*results.get_nowait()):
                    return
        while not handle(*results.get()):
            pass
    finally:
        stop.set()  # no new task for the pool; the running ones end before the error is raised
        feeder.join()


def _check_sidecar_names(out: Path, path: Path, side: dict[str, Any]) -> None:
    """The shard names a sidecar records are names the writer makes inside `out` (pipeline.fsutil.member,
    as every reader checks them), and each episode's shard is one of its task's shards: checked before the
    merge writes anything."""
    rows = [side.get(k) if isinstance(side, dict) else None for k in ("shards", "episodes")]
    if not all(isinstance(r, list) and all(isinstance(x, dict) for x in r) for r in rows):
        raise FormatError(f"{path}: not a task sidecar (expected 'shards' and 'episodes' lists of objects)")
    written = set()
    for i, row in enumerate(side["shards"]):
        written.add(member(str(out), row.get("file"), SHARD_NAME, f"{path} shards[{i}].file"))
    for i, ep in enumerate(side["episodes"]):
        where = f"{path} episodes[{i}].shard"
        if member(str(out), ep.get("shard"), SHARD_NAME, where) not in written:
            raise FormatError(f"{where}: {ep['shard']!r} is not one of the task's shards (shards[].file)")


def merge_dataset(out: Path) -> dict[str, Any]:
    """Merge the sidecars of every planned task into dataset.json, manifest.json, episodes.jsonl,
    stats.json and ingest_report.json (deterministic; run by the last rank or by `pipeline merge`)."""
    out = Path(out)
    plan = load_json(out / PLAN_FILE)
    sides = []
    for i, t in enumerate(plan["tasks"]):
        if not isinstance(t.get("task_id"), str) or not TASK_ID.fullmatch(t["task_id"]):
            raise IngestError(
                f"{out / PLAN_FILE}: tasks[{i}].task_id {t.get('task_id')!r} is not a task id this project "
                "writes ([A-Za-z0-9_.-], not starting with '.')"
            )
        path = sidecar_path(out, t["task_id"])
        if not path.exists():
            raise IngestError(
                f"{out}: task {t['task_id']} is not complete ({path.name} missing); "
                "run the ingest for every rank before merging"
            )
        sides.append(load_json(path))
        _check_sidecar_names(out, path, sides[-1])
    spec_json = None
    for side in sides:
        if side["spec"] is None:
            continue
        if spec_json is None:
            spec_json = side["spec"]
        elif side["spec"] != spec_json:
            raise IngestError(
                f"task {side['task_id']}: dataset spec differs from the first task's "
                f"({side['spec']} vs {spec_json})"
            )
    if spec_json is None:  # every episode was skipped (--skip-bad): the report says why, per episode
        skipped = [item for side in sides for item in side["skipped"]]
        atomic_write_bytes(out / REPORT_FILE, dumps({"skipped": skipped}))
        raise IngestError(
            "\n".join(
                [
                    f"{out}: no episode was converted: all {len(skipped)} were skipped as bad input "
                    f"(see {out / REPORT_FILE}):",
                    *skipped_lines(skipped),
                ]
            )
        )
    spec = DatasetSpec.from_json(spec_json)
    lines, shards, skipped = [], [], []
    frame_offset = 0
    for side in sides:
        shards.extend(side["shards"])
        skipped.extend(side["skipped"])
        for ep in side["episodes"]:
            row = {"episode_index": len(lines), "frame_offset": frame_offset, **ep}
            if isinstance(ep.get("metadata"), dict) and "report" in ep["metadata"]:
                # the per-frame conversion report (rosbag: stamps and ages of every feature, ~12 MB per
                # recorded hour) lives in ingest_report.json only: readers load episodes.jsonl on open
                row["metadata"] = {k: v for k, v in ep["metadata"].items() if k != "report"}
            frame_offset += ep["length"]
            lines.append(dumps(row, compact=True).decode())
    st = {
        key: stats.merge([s["stats"][key] for s in sides if s["stats"][key] is not None])
        for key in (STATE_KEY, ACTION_KEY)
    }
    st[STATE_KEY]["names"] = list(spec.state_names)
    st[ACTION_KEY]["names"] = list(spec.action_names)
    opts = plan["options"]
    descriptor = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "source": plan["source"],
        "spec": spec_json,
        "image_encoding": opts.get("image_encoding", "jpeg"),
        "jpeg_quality": opts.get("jpeg_quality"),
        "counts": {
            "episodes": len(lines),
            "frames": frame_offset,
            "shards": len(shards),
            "bytes": sum(s["bytes"] for s in shards),
            "skipped": len(skipped),
        },
        "options": opts,
    }
    atomic_write_bytes(out / EPISODES_FILE, "".join(lines).encode())
    atomic_write_bytes(out / STATS_FILE, dumps(st))
    atomic_write_bytes(out / MANIFEST_FILE, dumps({"schema_version": SCHEMA_VERSION, "shards": shards}))
    report: dict[str, Any] = {"skipped": skipped}
    # a source's per-episode conversion report (Episode.metadata["report"], e.g. the rosbag time
    # synchronisation's dropped frames and worst gaps), keyed by episode key
    episode_reports = {
        ep["key"]: ep["metadata"]["report"]
        for side in sides
        for ep in side["episodes"]
        if isinstance(ep.get("metadata"), dict) and "report" in ep["metadata"]
    }
    if episode_reports:
        report["episodes"] = episode_reports
    atomic_write_bytes(out / REPORT_FILE, dumps(report))
    atomic_write_bytes(out / DESCRIPTOR_FILE, dumps(descriptor))
    return {"merged": True, **descriptor["counts"], "skipped_episodes": skipped}


def skipped_lines(skipped: list[dict[str, str]]) -> list[str]:
    """One line per input `--skip-bad` skipped (ingest_report.json `skipped`): file, episode, key, error."""
    return [
        f"skipped {s['file']}: episode {s['episode']}: key {s['key']!r}: {' '.join(str(s['error']).split())}"
        for s in skipped
    ]
