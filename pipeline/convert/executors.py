"""Where shard tasks run: in this process, this machine's process pool, or a Ray cluster.

All call :func:`task_and_sidecar` with plain data (URLs, dataclasses), so a task runs the
same anywhere; ``done(task, result)`` is called in the driver as each one finishes, and
``progress(objects)`` as each frame of any task is converted (pool workers and Ray tasks
send their counts back through a queue, a few times a second).

Pool workers watch the driver: if it dies (kill -9), they exit within a second instead of
running on as orphans (and so does multiprocessing's resource tracker, once they are gone).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

import cv2

from ..format import manifest as M
from ..storage.files import canonical_json
from ..storage.store import Store
from .plan import Options, Task
from .tasks import TaskResult, run_task

EXECUTORS = ("local", "ray")
_SENTINEL = None
_progress_queue = None  # set in pool workers by _worker_init


def sidecar_bytes(task: Task, opts: Options, result: TaskResult) -> bytes:
    return canonical_json({"version": M.SIDECAR_VERSION, "fingerprint": task.fingerprint(opts), "result": result.to_json()})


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


def task_and_sidecar(src_url: str, out_url: str, task: Task, opts: Options, queue=None) -> dict:
    """Run one task, then leave its sidecar (the proof it finished) in the staging area."""
    queue = queue if queue is not None else _progress_queue
    report = Throttle(queue.put) if queue is not None else None
    try:
        result = run_task(src_url, out_url, task, opts, report)
    finally:
        if report is not None:
            report.flush()
    Store(out_url).write_bytes(M.sidecar_name(M.shard_stem(task.split, task.index)), sidecar_bytes(task, opts, result))
    return result.to_json()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)  # the driver is gone: nobody will commit what this worker writes


def _worker_init(queue, parent: int) -> None:
    global _progress_queue
    _progress_queue = queue
    cv2.setNumThreads(1)  # one process per core already
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def _drain(queue, progress) -> None:
    while (n := queue.get()) is not _SENTINEL:
        progress(n)


def run_local(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done, progress):
    if workers <= 1 or len(todo) <= 1:
        for t in todo:
            result = run_task(src.url, out.url, t, opts, progress)
            out.write_bytes(M.sidecar_name(M.shard_stem(t.split, t.index)), sidecar_bytes(t, opts, result))
            done(t, result.to_json())
        return
    # spawn, not fork: the parent may hold threads (tqdm, s3fs's event loop).
    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    drain = threading.Thread(target=_drain, args=(queue, progress), daemon=True)
    drain.start()
    try:
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, initializer=_worker_init,
                                 initargs=(queue, os.getpid())) as pool:
            futs = {pool.submit(task_and_sidecar, src.url, out.url, t, opts): t for t in todo}
            try:
                for fut in as_completed(futs):
                    done(futs[fut], fut.result())
            except BaseException:
                for f in futs:
                    f.cancel()
                raise
    finally:
        queue.put(_SENTINEL)
        drain.join(timeout=5)


def run_ray(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done, progress,
            address: str | None):
    try:
        import ray  # optional: the [ray] extra
        from ray.util.queue import Queue
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install 'monobev-data[ray]'") from None
    if not ray.is_initialized():
        # Local paths must be absolute so every node resolves them alike (shared FS or a URL);
        # the workers get this process's I/O settings (MONOBEV_*, AWS_*).
        env = {k: v for k, v in os.environ.items() if k.startswith(("MONOBEV_", "AWS_"))}
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False,
                 runtime_env={"env_vars": env}, **kwargs)
    queue = Queue()
    drain = threading.Thread(target=_drain, args=(queue, progress), daemon=True)
    drain.start()
    remote = ray.remote(num_cpus=1, max_retries=3, retry_exceptions=[OSError, ConnectionError])(task_and_sidecar)
    refs = {remote.remote(src.url, out.url, t, opts, queue): t for t in todo}
    pending = list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    done(refs[ref], ray.get(ref))
                except ray.exceptions.RayTaskError as e:
                    cause = getattr(e, "cause", None)  # the task's own exception (InputError, ...)
                    raise (cause if isinstance(cause, BaseException) else e) from None
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        queue.put(_SENTINEL)
        drain.join(timeout=5)
