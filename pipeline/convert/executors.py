"""Where shard tasks run: in this process, this machine's process pool, or a Ray cluster.

All call :func:`task_and_sidecar` with plain data (URLs, dataclasses), so a task runs the
same anywhere; ``done(task, result)`` is called in the driver as each one finishes, and
``progress(objects)`` as each frame of any task is converted (pool workers send their
counts back through a queue, Ray tasks to a counter actor, a few times a second).

Pool workers watch the driver: if it dies (kill -9), they exit within a second instead of
running on as orphans (and so does multiprocessing's resource tracker, once they are gone).
The pool forks where that is safe (:func:`pool_context`), else spawns.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, as_completed, wait

from ..format import layout as L
from ..format import manifest as M
from ..format.shards import warm_arrow
from ..sources.images import opencv_fork_safe, worker_setup
from ..storage.files import canonical_json
from ..storage.store import IoBudget, Store
from .plan import Options, Task
from .parts import PartResult, assemble, run_part
from .tasks import TaskResult, run_task

EXECUTORS = ("local", "ray")
# Settings a Ray job's runtime_env carries to its workers. A runtime_env is kept with the
# job's metadata and shown to whoever can list the cluster's jobs (dashboard, job API), so
# by default it carries no secret: names that look like one stay behind, and each node
# finds its credentials in its own chain (instance role, profile, its environment).
RAY_ENV_PREFIXES = ("MONOBEV_", "AWS_")
_SECRET_WORDS = ("SECRET", "TOKEN", "KEY", "PASSWORD", "CREDENTIAL", "AUTH")


def is_secret_name(name: str) -> bool:
    """Whether an environment variable's name says it holds a credential."""
    return any(w in name.upper() for w in _SECRET_WORDS)


def ray_env(environ: dict[str, str], forward_credentials: bool = False) -> dict[str, str]:
    """The environment a Ray job's workers get: this process's storage settings (endpoint,
    region, timeouts), credentials only with ``forward_credentials``."""
    return {k: v for k, v in sorted(environ.items())
            if k.startswith(RAY_ENV_PREFIXES) and (forward_credentials or not is_secret_name(k))}
_SENTINEL = None
_progress_queue = None  # set in pool workers by _worker_init


def leave_sidecar(out: Store, task: Task, opts: Options, result: TaskResult) -> dict:
    """Write a finished task's sidecar (the proof it finished) into the staging area;
    returns the result as plain data for ``done``."""
    doc = {"version": M.SIDECAR_VERSION, "fingerprint": task.fingerprint(opts), "result": result.to_json()}
    out.write_bytes(L.sidecar_name(L.shard_stem(task.split, task.index)), canonical_json(doc))
    return doc["result"]


class Throttle:
    """Sums progress counts and passes them to ``sink`` at most every ``every_s`` seconds."""

    def __init__(self, sink, every_s: float = 0.25):
        self.sink, self.every_s, self.n, self.t = sink, every_s, 0, time.monotonic()

    def __call__(self, n: int) -> None:
        self.n += n
        if time.monotonic() - self.t >= self.every_s:
            self.flush()

    def flush(self) -> None:
        if self.n:
            self.sink(self.n)
        self.n, self.t = 0, time.monotonic()


@contextlib.contextmanager
def _reporting(sink, every_s: float = 0.25):
    """A :class:`Throttle` over ``sink`` (default: a pool worker's queue; None: no progress),
    flushed at the end whatever happens."""
    sink = sink if sink is not None else (_progress_queue.put if _progress_queue is not None else None)
    report = Throttle(sink, every_s) if sink is not None else None
    try:
        yield report
    finally:
        if report is not None:
            report.flush()


def task_and_sidecar(src_url: str, out_url: str, task: Task, opts: Options, sink=None, every_s: float = 0.25,
                     budget: IoBudget | None = None) -> dict:
    """Run one task, then leave its sidecar in the staging area. ``sink(n)``: where progress
    counts go, at most every ``every_s`` (default: a pool worker's queue, if any);
    ``budget``: the command's storage budget (a worker counts its own waits)."""
    budget = IoBudget() if budget is None else budget
    with _reporting(sink, every_s) as report:
        result = run_task(src_url, out_url, task, opts, report, budget)
    return leave_sidecar(Store(out_url, budget), task, opts, result)


def part_job(src_url: str, out_url: str, task: Task, part: int, opts: Options, budget: IoBudget | None = None) -> PartResult:
    """One part of a task in a pool worker (progress through the worker's queue)."""
    with _reporting(None) as report:
        return run_part(src_url, out_url, task, part, opts, report, budget)


def finish_parts(out: Store, task: Task, opts: Options, parts) -> dict:
    """Write a task's shard from its parts (in the driver, as they arrive), then its sidecar."""
    return leave_sidecar(out, task, opts, assemble(out.url, task, parts, out.budget))


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)  # the driver is gone: nobody will commit what this worker writes


def _worker_init(queue, parent: int) -> None:
    global _progress_queue
    _progress_queue = queue
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()  # first: even a stuck set-up exits
    worker_setup()


def _drain(queue, progress) -> None:
    while (n := queue.get()) is not _SENTINEL:
        progress(n)


def _result(fut, whole: dict, done):
    """``fut``'s result; meanwhile each whole-task future in ``whole`` (future -> task) that
    finishes goes to ``done``, so a failed one stops the run at once."""
    while whole and not fut.done():
        finished, _ = wait([fut, *whole], return_when=FIRST_COMPLETED)
        for f in finished:
            if f in whole:
                done(whole.pop(f), f.result())
    return fut.result()


def run_local(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done, progress):
    """Tasks in a pool of ``workers`` processes. The last ``workers`` tasks run as their
    parts (``Task.parts``; the module .parts), queued after the whole tasks, and the driver
    writes each of those shards from its parts, in order (the same bytes). Whole shards
    alone would leave workers idle at the end while the last ones finish (10 shards on 8
    workers: 6 idle for a whole shard); the parts fill the pool until the end, and a dataset
    of fewer shards than workers uses them all. Tasks planned without parts run whole."""
    if workers <= 1 or not todo:
        for t in todo:
            done(t, leave_sidecar(out, t, opts, run_task(src.url, out.url, t, opts, progress, out.budget)))
        return
    cut = max(0, len(todo) - workers)
    parted = [t for t in todo[cut:] if len(t.parts) > 1]
    whole = todo[:cut] + [t for t in todo[cut:] if len(t.parts) <= 1]  # one part: as fast whole, without the driver
    ctx = pool_context()
    queue = ctx.SimpleQueue()
    # the drain thread starts after the pool's first submit, which forks every worker
    drain = threading.Thread(target=_drain, args=(queue, progress), daemon=True)
    warm = threading.Thread(target=warm_arrow, daemon=True)  # before the driver's first table
    try:
        jobs = len(whole) + sum(len(t.parts) for t in parted)
        # the first submit forks every worker; the driver itself runs no OpenCV meanwhile
        with opencv_fork_safe(), ProcessPoolExecutor(min(workers, jobs), mp_context=ctx, initializer=_worker_init,
                                                     initargs=(queue, os.getpid())) as pool:
            whole_futs = {pool.submit(task_and_sidecar, src.url, out.url, t, opts, budget=out.budget): t for t in whole}
            part_futs = {t: [pool.submit(part_job, src.url, out.url, t, i, opts, out.budget) for i in range(len(t.parts))]
                         for t in parted}
            drain.start()  # the workers are forked by now: threads are safe
            if parted:
                warm.start()

            def results(fs: list, last: bool):
                for i in range(len(fs)):
                    # the list lets go of each future as it is taken: an appended part's bytes
                    # are freed at once, not when its whole shard is done
                    fut, fs[i] = fs[i], None
                    yield _result(fut, whole_futs, done)
                if last:  # nothing left to queue: idle workers exit while the driver writes the shard
                    pool.shutdown(wait=False)

            try:
                for i, (t, fs) in enumerate(part_futs.items()):  # in order: the first bad part in order fails the run
                    done(t, finish_parts(out, t, opts, results(fs, i == len(part_futs) - 1)))
                for fut in as_completed(whole_futs):
                    done(whole_futs[fut], fut.result())
            except BaseException:
                for f in [*whole_futs, *(f for fs in part_futs.values() for f in fs if f is not None)]:
                    f.cancel()
                raise
    finally:
        if warm.ident is not None:
            warm.join()  # a later pool in this process may fork only without it (pool_context)
        if drain.is_alive():
            queue.put(_SENTINEL)
            drain.join(timeout=5)


def pool_context():
    """fork where it is safe, else spawn. A forked worker starts in milliseconds with every
    module already imported; a spawned one imports cv2, numpy and pyarrow again
    (docs/benchmarks.md, "Behind the code"). Forking is safe only from a single-threaded process (a thread's held locks would be
    inherited) that has not loaded torch (its OpenMP pool does not survive a fork). OpenCV's
    pool threads, which ``threading`` does not see, are stopped for the fork instead: the
    pool forks inside :func:`~..sources.images.opencv_fork_safe`."""
    if sys.platform.startswith("linux") and threading.active_count() == 1 and "torch" not in sys.modules:
        return mp.get_context("fork")
    return mp.get_context("spawn")


class _RaySink:
    """Progress from a Ray task: fire-and-forget calls on the driver's counter actor. A task
    that waited on a call (``ray.util.queue.Queue.put`` does) would count as blocked, and
    Ray would start another worker on its CPU and pay a new worker's imports every few
    shards (docs/benchmarks.md, "Behind the code")."""

    def __init__(self, counter):
        self.counter = counter

    def __call__(self, n: int) -> None:
        self.counter.add.remote(n)


def ray_task(src_url: str, out_url: str, task: Task, opts: Options, counter, budget: IoBudget | None = None) -> dict:
    """:func:`task_and_sidecar` in a Ray worker, set up as pool workers are."""
    worker_setup()
    # an actor call costs more than a pipe write: once a second is enough for a cluster's bar
    return task_and_sidecar(src_url, out_url, task, opts, _RaySink(counter), every_s=1.0, budget=budget)


def _counter_class(ray):
    @ray.remote(num_cpus=0)
    class Counter:
        """Progress counts the tasks add and the driver takes (both without blocking a task)."""

        def __init__(self):
            self.n = 0

        def add(self, n: int) -> None:
            self.n += n

        def take(self) -> int:
            n, self.n = self.n, 0
            return n

    return Counter


def run_ray(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done, progress,
            address: str | None, forward_credentials: bool = False):
    try:
        import ray  # optional: the [ray] extra
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install 'monobev-data[ray]'") from None
    if not ray.is_initialized():
        # Local paths must be absolute so every node resolves them alike (shared FS or a URL);
        # the workers get this process's storage settings, secrets only if asked (ray_env).
        env = ray_env(dict(os.environ), forward_credentials)
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False,
                 runtime_env={"env_vars": env}, **kwargs)
    counter = _counter_class(ray).remote()
    remote = ray.remote(num_cpus=1, max_retries=3, retry_exceptions=[OSError, ConnectionError])(ray_task)
    refs = {remote.remote(src.url, out.url, t, opts, counter, out.budget): t for t in todo}
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            progress(ray.get(counter.take.remote()))
            for ref in ready:
                try:
                    done(refs[ref], ray.get(ref))
                except ray.exceptions.RayTaskError as e:
                    cause = getattr(e, "cause", None)  # the task's own exception (InputError, ...)
                    raise (cause if isinstance(cause, BaseException) else e) from None
        progress(ray.get(counter.take.remote()))  # what arrived after the last poll
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        ray.kill(counter)
