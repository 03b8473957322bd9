"""Where shard tasks run: this machine's process pool, or a Ray cluster.

Both call :func:`task_and_sidecar` with plain data (URLs, dataclasses), so a task runs
the same anywhere; ``done(task, result)`` is called in the driver as each one finishes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed

import cv2

from ..format import manifest as M
from ..storage.files import canonical_json
from ..storage.store import Store
from .plan import Options, Task
from .tasks import TaskResult, run_task

EXECUTORS = ("local", "ray")


def default_workers() -> int:
    return os.cpu_count() or 1


def sidecar_bytes(task: Task, opts: Options, result: TaskResult) -> bytes:
    return canonical_json({"version": M.SIDECAR_VERSION, "fingerprint": task.fingerprint(opts), "result": result.to_json()})


def task_and_sidecar(src_url: str, out_url: str, task: Task, opts: Options) -> dict:
    result = run_task(src_url, out_url, task, opts)
    Store(out_url).write_bytes(M.sidecar_name(M.shard_stem(task.split, task.index)), sidecar_bytes(task, opts, result))
    return result.to_json()


def _worker_init() -> None:
    cv2.setNumThreads(1)  # one process per core already


def run_local(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done):
    if workers <= 1 or len(todo) <= 1:
        for t in todo:
            done(t, task_and_sidecar(src.url, out.url, t, opts))
        return
    # spawn, not fork: the parent may hold threads (tqdm, s3fs's event loop).
    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn"), initializer=_worker_init) as pool:
        futs = {pool.submit(task_and_sidecar, src.url, out.url, t, opts): t for t in todo}
        try:
            for fut in as_completed(futs):
                done(futs[fut], fut.result())
        except BaseException:
            for f in futs:
                f.cancel()
            raise


def run_ray(src: Store, out: Store, todo: list[Task], opts: Options, workers: int, done, address: str | None):
    try:
        import ray  # optional: the [ray] extra
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install 'monobev-data[ray]'") from None
    if not ray.is_initialized():
        # Local paths must be absolute so every node resolves them alike (shared FS or a URL).
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False, **kwargs)
    remote = ray.remote(num_cpus=1, max_retries=3, retry_exceptions=[OSError, ConnectionError])(task_and_sidecar)
    refs = {remote.remote(src.url, out.url, t, opts): t for t in todo}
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
