"""Where `pipeline ingest` and `pipeline cache-vggt` run their per-task function: the executors under both
drivers (docs/cluster.md says how to run each; docs/design_notes.md, "Executors", why it is built this way).

- `local` (the default): this machine. Ingest runs its tasks in --workers processes (pipeline.ingest),
  cache-vggt in its own process. With RANK/WORLD_SIZE (torchrun) or SLURM_PROCID/SLURM_NTASKS (srun) set, each
  rank takes the static share i % WORLD_SIZE of the plan and the last rank to finish merges: the static
  executor of SLURM and torchrun jobs, coordinated through the output files only.
- `ray`: one driver (this process) joins a Ray cluster (`--ray-address`, else RAY_ADDRESS, else Ray's own
  lookup) and hands the work out as workers become free, largest first. Ingest: one Ray task per planned task
  (`ray_ingest`). Cache-vggt: whole dataset shards fed to a pool of actors that each load the encoder once
  (`EncoderPool`; num_gpus=1 per actor on GPUs, num_cpus=1 without). A worker or actor that dies (node lost,
  OOM kill) is retried up to MAX_RETRIES times; an exception raised by the task itself (bad input) is not
  retried: it stops the run once, on the driver, as it does under the local executor. The merge (ingest) and
  cache.json (cache-vggt) are written on the driver once every task is complete.

Every executor calls the same per-task function (`pipeline.ingest.process_task`, `pipeline.cache.cache_shard`:
temporary names, atomic renames, the checksum sidecar last), so each writes the same bytes, a retry replaces
whatever a dead attempt left, and rerunning the command after the driver itself was killed skips every task
whose sidecar matches. Paths are used as given, relative to the driver's working directory, which each task
enters first: on a multi-node cluster the data and that directory must be on a filesystem every node mounts
at the same path.

Test hook, for tests/test_executors_ray.py only: with GWM_VLA_TEST_CRASH_ONCE=<path> in the driver's
environment, the first Ray task or actor call that creates <path> leaves a partial temporary file and a stray
output file behind and ends its worker process with os._exit(1), as a killed node would; Ray's retry has to
clean up after it and write the same bytes.
"""

from __future__ import annotations

import contextlib
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import ray
from ray.exceptions import RayError, RayTaskError

from pipeline.fsutil import TMP_SUFFIX
from pipeline.ingest import IngestError, process_task, remove_task_files
from pipeline.options import IngestOptions
from pipeline.schema import SHARD_DIR
from pipeline.sources.base import Task

if TYPE_CHECKING:
    import torch

    from pipeline.cache import CacheOptions, Encoder

MAX_RETRIES = 3  # Ray retries of a task (or restarts of an actor) after its worker process or node died
CRASH_HOOK = "GWM_VLA_TEST_CRASH_ONCE"  # test-only, see the module docstring
STOP_WAIT_S = 120.0  # after a failure: how long the driver waits for the tasks still running to stop


class ExecutorError(RuntimeError):
    """The cluster could not complete a task (its worker or node died more than MAX_RETRIES times, or Ray
    failed otherwise); complete tasks are kept, so rerunning the same command resumes."""


@contextlib.contextmanager
def ray_connection(address: str | None) -> Iterator[None]:
    """Join the Ray cluster at `address` (None: RAY_ADDRESS, else the latest cluster started on this machine,
    else a new local one) unless this process has joined one already (a caller that ran ray.init itself, as
    the tests do); a connection opened here is closed again on exit."""
    if ray.is_initialized():
        yield
        return
    ray.init(address=address)
    try:
        yield
    finally:
        ray.shutdown()


def largest_first(sizes: Sequence[float]) -> list[int]:
    """Submission order: the indices of `sizes`, largest first, plan order among equal sizes."""
    return sorted(range(len(sizes)), key=lambda i: -sizes[i])


def task_bytes(task: Task) -> int:
    """Size estimate of an ingest task: the bytes of its input files (of every file under a directory)."""
    total = 0
    for path in map(Path, task.paths):
        if path.is_file():
            total += path.stat().st_size
        elif path.is_dir():
            total += sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return total


def result_of(ref: ray.ObjectRef, what: str) -> Any:
    """ray.get of one task: an exception the task raised comes back as itself (a BadEpisode names its file,
    record and key, as under the local executor); a failure of the cluster as ExecutorError."""
    try:
        return ray.get(ref)
    except RayTaskError as e:  # raised by the task function itself: never retried (retry_exceptions=False)
        raise e.cause from e
    except RayError as e:  # a dead worker, node or actor after MAX_RETRIES retries, a cancelled task
        raise ExecutorError(
            f"{what} did not complete on the Ray cluster ({type(e).__name__}: {e}); "
            "rerun the same command to resume (complete tasks are kept)"
        ) from e


def stop(refs: list[ray.ObjectRef], cancel: bool) -> None:
    """After a failure: cancel the tasks of `refs` not started yet (and interrupt running ones: their
    per-task function removes its files), then wait for all of them to finish, so that no task still writes
    into the output once the driver returns."""
    if cancel:
        for ref in refs:
            ray.cancel(ref)
    if refs:
        ray.wait(refs, num_returns=len(refs), timeout=STOP_WAIT_S)


def run_tasks(
    fn: Callable[..., Any],
    calls: Sequence[tuple[Any, ...]],
    sizes: Sequence[float],
    on_done: Callable[[int, Any], None],
    *,
    max_in_flight: int | None = None,
    num_cpus: float = 1.0,
) -> None:
    """Run fn(*calls[i]) for every i as Ray tasks, largest sizes[i] first, at most `max_in_flight` submitted at
    once (None: all; the cluster's free CPUs decide), and call on_done(i, result) on the driver as each one
    completes. A task whose worker or node died is retried up to MAX_RETRIES times; an exception raised by `fn`
    is not: the tasks not started yet are cancelled, the running ones waited for, and it is raised here."""
    remote = ray.remote(fn).options(num_cpus=num_cpus, max_retries=MAX_RETRIES, retry_exceptions=False)
    queue = deque(largest_first(sizes))
    pending: dict[ray.ObjectRef, int] = {}

    def submit() -> None:
        while queue and (max_in_flight is None or len(pending) < max_in_flight):
            i = queue.popleft()
            pending[remote.remote(*calls[i])] = i

    submit()
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i = pending.pop(ref)
                on_done(i, result_of(ref, f"task {i} ({fn.__name__})"))
            submit()
    except BaseException:
        stop(list(pending), cancel=True)
        raise


def _claim(marker: str) -> bool:
    """True for the one caller that creates `marker` (O_EXCL); the test hook fires once per marker."""
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def _die_mid_task(directory: Path, temporary: str, stray: str) -> None:
    """The test hook: leave what a worker killed mid-task leaves (a partial temporary, a file that no complete
    task would keep), then end the worker process without any cleanup."""
    (directory / f".{temporary}{TMP_SUFFIX}").write_bytes(b"partial: the worker died here")
    (directory / stray).write_bytes(b"stray: the worker died here")
    os._exit(1)


def ingest_task(
    source_name: str, args: IngestOptions, task: Task, out: Path, cwd: str, crash: str | None
) -> dict[str, Any]:
    """One planned ingest task on a Ray worker: enter the driver's working directory, remove what an earlier
    attempt of this task left (a retry after a dead worker), then pipeline.ingest.process_task."""
    os.chdir(cwd)
    remove_task_files(out, task.task_id)
    if crash is not None and _claim(crash):
        _die_mid_task(out / SHARD_DIR, f"{task.task_id}-000.gwms", f"{task.task_id}-999.gwms")
    return process_task(source_name, args, task, out)


def ray_ingest(source_name: str, args: IngestOptions, todo: list[Task], out: Path, bar) -> int:
    """The tasks `todo` of an ingest on Ray, largest input first (pipeline.ingest calls this for --executor
    ray, then merges on the driver); `bar` advances on the driver as tasks complete. Returns the frames
    written."""
    if not todo:
        return 0
    frames = 0

    def done(i: int, summary: dict[str, Any]) -> None:
        nonlocal frames
        frames += summary["frames"]
        bar.update(1)
        bar.set_postfix(frames=frames)

    with ray_connection(args.ray_address):
        shared = ray.put(args)  # one copy in the object store, not one per task
        crash, cwd = os.environ.get(CRASH_HOOK), os.getcwd()
        calls = [(source_name, shared, t, out, cwd, crash) for t in todo]
        try:
            run_tasks(
                ingest_task, calls, [task_bytes(t) for t in todo], done, max_in_flight=args.ray_max_tasks
            )
        except ExecutorError as e:
            raise IngestError(str(e)) from e
    return frames


class _Frames:
    """A progress bar stand-in inside an actor: counts the frames cache_shard reports."""

    def __init__(self) -> None:
        self.n = 0

    def update(self, n: int) -> None:
        self.n += n


class ShardEncoder:
    """A Ray actor (EncoderPool makes it one): loads the encoder once, then caches the whole dataset shards
    it is handed (pipeline.cache.cache_shard, as the local executor runs it)."""

    def __init__(
        self,
        args: CacheOptions,
        device_type: str,
        autocast: torch.dtype | None,
        encoder: Encoder | None,
        cwd: str,
    ):
        import torch

        from pipeline.cache import load_encoder
        from pipeline.dataset import ShardedDataset

        os.chdir(cwd)
        self.device = torch.device(device_type)  # cuda: the one GPU Ray gave this actor
        self.encoder = encoder if encoder is not None else load_encoder(args, self.device, autocast)
        self.dataset = ShardedDataset(args.dataset)

    def describe(self) -> dict[str, Any]:
        """What the driver needs of the encoder to name and describe the cache (pipeline.cache.Encoder)."""
        e = self.encoder
        return {
            "depth": e.depth,
            "patch_size": e.patch_size,
            "name": e.name,
            "weights_sha256": e.weights_sha256,
            "note": e.note,
        }

    def cache(
        self,
        row: dict[str, Any],
        episodes: list[int],
        views: list[str],
        opts: dict[str, Any],
        cache_dir: str,
        crash: str | None,
    ) -> int:
        """Cache one dataset shard (its temporaries from a dead attempt removed first); returns its frames."""
        from pipeline.cache import cache_shard

        stem, out = Path(row["file"]).stem, Path(cache_dir)
        for p in out.glob(f".{stem}.tokens*{TMP_SUFFIX}"):
            p.unlink()
        if crash is not None and _claim(crash):
            _die_mid_task(out, f"{stem}.tokens", f"{stem}.tokens")
        frames = _Frames()
        cache_shard(self.encoder, self.dataset, views, opts, out, row, episodes, 0, 1, self.device, frames)
        return frames.n


def _encoded_by_actors(images: Any, layer: int) -> Any:
    raise RuntimeError("with --executor ray the encoder runs in the actors of pipeline.executors.EncoderPool")


class EncoderPool:
    """The encoder actors of one `cache-vggt --executor ray` run: one per GPU of the cluster (num_gpus=1),
    or per CPU on a CPU-only cluster (num_cpus=1), or --ray-actors; never more than there are shards to do."""

    def __init__(self, args: CacheOptions):
        import torch

        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        on_gpu = args.device == "cuda" or (args.device == "auto" and gpus > 0)
        self.args = args
        self.device = torch.device("cuda" if on_gpu else "cpu")
        self.size = args.ray_actors or (gpus if on_gpu else max(1, int(resources.get("CPU", 1))))
        if self.size < 1:
            raise ValueError(
                "cache-vggt --executor ray --device cuda: the Ray cluster has no GPU now; add GPU nodes, or give "
                "--ray-actors N to wait for an autoscaler to add them"
            )
        self.actors: list[Any] = []
        self._encoder: Encoder | None = None
        self._autocast: torch.dtype | None = None

    def _new_actor(self) -> Any:
        resources = {"num_gpus": 1} if self.device.type == "cuda" else {"num_cpus": 1}
        actor = ray.remote(ShardEncoder).options(
            max_restarts=MAX_RETRIES, max_task_retries=MAX_RETRIES, **resources
        )
        return actor.remote(self.args, self.device.type, self._autocast, self._encoder, os.getcwd())

    def start(self, encoder: Encoder | None, autocast: torch.dtype | None) -> Encoder:
        """Start the first actor (it loads `encoder`, or the one of the options) and return the encoder's
        description for the driver (its encode runs only in the actors)."""
        from pipeline.cache import Encoder

        self._encoder, self._autocast = encoder, autocast
        self.actors = [self._new_actor()]
        info = result_of(self.actors[0].describe.remote(), "the first encoder actor")
        return Encoder(_encoded_by_actors, **info)

    def cache(
        self,
        todo: list[dict[str, Any]],
        episodes: dict[str, list[int]],
        views: list[str],
        opts: dict[str, Any],
        cache_dir: Path,
        bar,
    ) -> None:
        """Cache the manifest rows `todo` (episodes[file]: their episode indices), most frames first, each to
        the next free actor; `bar` advances by each shard's frames on the driver."""
        while len(self.actors) < min(self.size, len(todo)):
            self.actors.append(self._new_actor())
        queue = deque(todo[i] for i in largest_first([int(r["frames"]) for r in todo]))
        idle = list(self.actors)
        running: dict[ray.ObjectRef, tuple[Any, dict[str, Any]]] = {}
        crash = os.environ.get(CRASH_HOOK)
        try:
            while queue or running:
                while queue and idle:
                    actor, row = idle.pop(), queue.popleft()
                    call = actor.cache.remote(row, episodes[row["file"]], views, opts, str(cache_dir), crash)
                    running[call] = (actor, row)
                done, _ = ray.wait(list(running), num_returns=1)
                for ref in done:
                    actor, row = running.pop(ref)
                    bar.update(result_of(ref, f"cache-vggt of {row['file']}"))
                    idle.append(actor)
        except Exception:
            stop(list(running), cancel=False)  # the shards in progress complete (kept for a rerun)
            raise

    def close(self) -> None:
        for actor in self.actors:
            ray.kill(actor)
        self.actors = []


def ray_cache_vggt(args: CacheOptions, encoder: Encoder | None = None) -> dict[str, Any]:
    """`pipeline cache-vggt --executor ray`: join the cluster, open the encoder pool and run the cache driver
    (pipeline.cache.run_cache_vggt) with it; cache.json is written on the driver, the actors stop at the end."""
    from pipeline.cache import run_cache_vggt

    with ray_connection(args.ray_address):
        pool = EncoderPool(args)
        try:
            return run_cache_vggt(args, encoder, pool)
        finally:
            pool.close()
