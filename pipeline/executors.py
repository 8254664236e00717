"""Where `pipeline ingest` and `pipeline cache-vggt` run their per-task function: the executors under both
drivers (docs/cluster.md says how to run each; docs/design_notes.md, "Executors", why it is built this way).

- `local` (the default): this machine. Ingest runs its tasks in --workers processes (pipeline.ingest),
  cache-vggt in its own process. With RANK/WORLD_SIZE (torchrun) or SLURM_PROCID/SLURM_NTASKS (srun) set, each
  rank takes the static share i % WORLD_SIZE of the plan and the last rank to finish merges: the static
  executor of SLURM and torchrun jobs, coordinated through the output files only.
- `ray`: one driver (this process) joins a Ray cluster (`--ray-address`, else RAY_ADDRESS, else Ray's own
  lookup) and hands the work out as workers become free, largest first. Ingest: one Ray task per planned task
  (`ray_ingest`). Cache-vggt: whole dataset shards fed to a pool of actors that each load the encoder once
  (`ActorPool`; num_gpus=1 per actor on GPUs, num_cpus=1 without). A worker or actor that dies (node lost,
  OOM kill) is retried up to MAX_RETRIES times; an exception raised by the task itself (bad input) is not
  retried: it stops the run once, on the driver, as it does under the local executor. The merge (ingest) and
  cache.json (cache-vggt) are written on the driver once every task is complete.

Every executor calls the same per-task function (`pipeline.ingest.process_task`, `pipeline.cache.cache_shard`:
temporary names, atomic renames, the checksum sidecar last), so each writes the same bytes. The stages hand
those functions (and the clean-up of a dead attempt's files) to the executors here, which import neither
stage: the drivers call down into this module, never the other way round. A retry replaces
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
import functools
import os
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import ray
from ray.exceptions import RayError, RayTaskError

from pipeline.fsutil import TMP_SUFFIX
from pipeline.options import IngestOptions
from pipeline.schema import SHARD_DIR
from pipeline.sources.base import Task

if TYPE_CHECKING:
    import torch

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


def retried_task(
    fn: Callable[..., Any],
    cleanup: Callable[[], None],
    crash_files: tuple[Path, str, str],
    cwd: str,
    crash: str | None,
    *args: Any,
) -> Any:
    """One task on a Ray worker: enter the driver's working directory, `cleanup()` what an earlier attempt of
    this task left (a retry after a dead worker), then fn(*args). `crash_files`: (directory, temporary,
    stray) names of this task's output, for the test hook."""
    os.chdir(cwd)
    cleanup()
    if crash is not None and _claim(crash):
        _die_mid_task(*crash_files)
    return fn(*args)


def ray_ingest(
    process: Callable[[str, IngestOptions, Task, Path], dict[str, Any]],
    remove: Callable[[Path, str], None],
    source_name: str,
    args: IngestOptions,
    todo: list[Task],
    out: Path,
    bar,
) -> int:
    """The tasks `todo` of an ingest on Ray, largest input first (pipeline.ingest calls this for --executor
    ray, then merges on the driver): process(source_name, args, task, out) for each, after remove(out,
    task_id) of what a dead attempt left. `bar` advances on the driver as tasks complete. Returns the frames
    written; a cluster failure raises ExecutorError."""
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
        calls = [
            (
                process,
                functools.partial(remove, out, t.task_id),
                (out / SHARD_DIR, f"{t.task_id}-000.gwms", f"{t.task_id}-999.gwms"),
                cwd,
                crash,
                source_name,
                shared,
                t,
                out,
            )
            for t in todo
        ]
        run_tasks(retried_task, calls, [task_bytes(t) for t in todo], done, max_in_flight=args.ray_max_tasks)
    return frames


class _Frames:
    """A progress bar stand-in inside an actor: counts the frames the item function reports."""

    def __init__(self) -> None:
        self.n = 0

    def update(self, n: int) -> None:
        self.n += n


class StatefulWorker:
    """A Ray actor (ActorPool makes it one): builds its state once, `setup(device)` (cache-vggt: loads the
    encoder and opens the dataset), then runs every item it is handed with it."""

    def __init__(self, setup: Callable[[torch.device], Any], device_type: str, cwd: str):
        import torch

        os.chdir(cwd)
        self.device = torch.device(device_type)  # cuda: the one GPU Ray gave this actor
        self.state = setup(self.device)

    def describe(self, fn: Callable[[Any], dict[str, Any]]) -> dict[str, Any]:
        """fn(state): what the driver needs to know of this actor's state (cache-vggt: the encoder's shape)."""
        return fn(self.state)

    def run(
        self,
        fn: Callable[..., None],
        item: tuple[Any, ...],
        cleanup: Callable[[], None],
        crash_files: tuple[Path, str, str],
        crash: str | None,
    ) -> int:
        """cleanup() of what a dead attempt left, then fn(state, device, *item, bar); returns the count `fn`
        reported to its bar (cache-vggt: frames)."""
        cleanup()
        if crash is not None and _claim(crash):
            _die_mid_task(*crash_files)
        frames = _Frames()
        fn(self.state, self.device, *item, frames)
        return frames.n


class ActorPool:
    """The actors of one `--executor ray` run that keep state between items (cache-vggt: the encoder): one per
    GPU of the cluster (num_gpus=1), or per CPU on a CPU-only cluster (num_cpus=1), or `actors`; never more
    than there are items to do."""

    def __init__(self, device: str, actors: int | None):
        """`device`: cuda / cpu / auto (cuda when the cluster has GPUs); `actors`: None for the default size."""
        import torch

        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        on_gpu = device == "cuda" or (device == "auto" and gpus > 0)
        self.device = torch.device("cuda" if on_gpu else "cpu")
        self.size = actors or (gpus if on_gpu else max(1, int(resources.get("CPU", 1))))
        if self.size < 1:
            raise ValueError(
                "cache-vggt --executor ray --device cuda: the Ray cluster has no GPU now; add GPU nodes, or give "
                "--ray-actors N to wait for an autoscaler to add them"
            )
        self.actors: list[Any] = []
        self._setup: Callable[[torch.device], Any] | None = None

    def _new_actor(self) -> Any:
        resources = {"num_gpus": 1} if self.device.type == "cuda" else {"num_cpus": 1}
        actor = ray.remote(StatefulWorker).options(
            max_restarts=MAX_RETRIES, max_task_retries=MAX_RETRIES, **resources
        )
        return actor.remote(self._setup, self.device.type, os.getcwd())

    def start(
        self, setup: Callable[[torch.device], Any], describe: Callable[[Any], dict[str, Any]]
    ) -> dict[str, Any]:
        """Start the first actor (it runs setup(device); so does every later one) and return describe(state)
        from it, for the driver."""
        self._setup = setup
        self.actors = [self._new_actor()]
        return result_of(self.actors[0].describe.remote(describe), "the first actor")

    def run(
        self,
        fn: Callable[..., None],
        items: list[tuple[Any, ...]],
        sizes: list[float],
        cleanups: list[Callable[[], None]],
        crash_files: list[tuple[Path, str, str]],
        names: list[str],
        bar,
    ) -> None:
        """fn(state, device, *items[i], bar) for every i on the next free actor, largest sizes[i] first, each
        after cleanups[i]() (a retry's leftovers); `bar` advances on the driver by what each item reported.
        An exception of an item stops the run after the items in progress complete (kept for a rerun)."""
        while len(self.actors) < min(self.size, len(items)):
            self.actors.append(self._new_actor())
        queue = deque(largest_first(sizes))
        idle = list(self.actors)
        running: dict[ray.ObjectRef, tuple[Any, int]] = {}
        crash = os.environ.get(CRASH_HOOK)
        try:
            while queue or running:
                while queue and idle:
                    actor, i = idle.pop(), queue.popleft()
                    call = actor.run.remote(fn, items[i], cleanups[i], crash_files[i], crash)
                    running[call] = (actor, i)
                done, _ = ray.wait(list(running), num_returns=1)
                for ref in done:
                    actor, i = running.pop(ref)
                    bar.update(result_of(ref, names[i]))
                    idle.append(actor)
        except Exception:
            stop(list(running), cancel=False)  # the items in progress complete (kept for a rerun)
            raise

    def close(self) -> None:
        for actor in self.actors:
            ray.kill(actor)
        self.actors = []
