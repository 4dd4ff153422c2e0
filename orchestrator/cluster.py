"""The Dask cluster of a study: a local one (worker processes that ignore the terminal's
Ctrl-C and report a crash as the point's failure) or an existing one, and the scheduling
of the points' tasks on it."""

from __future__ import annotations

import contextlib
import heapq
import os
import queue
import sys
import uuid

from . import interrupt
from .study_points import error_text


def usable_cpus() -> int:
    """The cores this process may run on (its affinity where the platform has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None, closing: list | None = None):
    """A distributed Client: on the cluster at ``scheduler``, or on a local cluster of
    ``workers`` worker processes with one thread and one BLAS thread each, which ignore the
    terminal's Ctrl-C (the client stops them) and report a crash as the task's failure.
    ``closing``: a list that gets a thread closing the local cluster, when the block ended
    without an exception (the caller joins it, :func:`wait_closed`); else it is closed here."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    blas = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                             "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")}
    config = {"distributed.nanny.pre-spawn-environ": {**dask.config.get("distributed.nanny.pre-spawn-environ", {}),
                                                      **blas},
              "distributed.scheduler.allowed-failures": 0,      # a crashed point is not run again
              "distributed.scheduler.worker-saturation": 1.0,    # one task per worker (the client sends no more)
              "distributed.worker.daemon": True,
              "distributed.admin.tick.limit": "1h",              # a long FMU call is no stall
              "distributed.worker.memory.target": False, "distributed.worker.memory.spill": False}
    with dask.config.set(config):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                               silence_logs=logging.CRITICAL, preload=["orchestrator.dask_worker"])
        WORKER_EXITCODES.clear()

        def close(client=None):
            processes = worker_processes(cluster)
            try:
                if client is not None:
                    client.close()
            finally:
                cluster.close(timeout=20)
            WORKER_EXITCODES[:] = [p.exitcode for p in processes]

        try:
            client = Client(cluster)
        except BaseException:
            close()
            raise
        try:
            yield client
        except BaseException:
            close(client)
            raise
        if closing is None:
            close(client)
        else:                   # the workers stop while the client draws its figures
            import threading

            thread = threading.Thread(target=close, args=(client,), name="memwing-close-cluster", daemon=True)
            thread.start()
            closing.append(thread)


def wait_closed(closing: list, stream=None) -> None:
    """Join the threads closing local clusters (dask_client) and say if a worker process
    exited with another status than 0."""
    if not closing:
        return
    for thread in closing:
        thread.join(timeout=60)
    closing.clear()
    bad = [code for code in WORKER_EXITCODES if code not in (0, None)]
    if bad:
        (stream or sys.stderr).write(f"note: {len(bad)} worker process(es) exited with status "
                                     f"{', '.join(map(str, bad))} at shutdown (the points they finished are whole)\n")


WORKER_EXITCODES: list = []   # exit statuses of the last local cluster's worker processes


def worker_processes(cluster) -> list:
    """The multiprocessing.Process of each worker of a local cluster (its exit status is checked)."""
    found = []
    for nanny in list(getattr(cluster, "workers", {}).values()):
        process = getattr(getattr(nanny, "process", None), "process", None)
        if process is not None:
            found.append(process)
    return found


def compute(study, todo: list, workers: int, scheduler: str | None, stream, tasks) -> None:
    """Run the tasks of the points ``todo`` of ``study`` (a solve, then the files: ``tasks``)
    on Dask, and hand each point's row to ``study.finish``; a progress bar on ``stream``.
    At most one task per worker thread runs at a time, chosen here: the larger lattices
    first, and a point's files after at most as many later solves as there are threads, so
    that folders appear as the study goes and the last files spread over the workers. One
    task per thread also means that a worker that dies takes only its own point with it."""
    from tqdm import tqdm

    where = scheduler or f"a local Dask cluster of {workers} worker process{'es' if workers > 1 else ''}"
    stream.write(f"{study.kind}: computing {len(todo)} point{'s' if len(todo) > 1 else ''} on {where}\n")
    stream.flush()
    bar = tqdm(total=len(todo), unit="point", desc=study.kind, file=stream, disable=not stream.isatty(),
               dynamic_ncols=True, leave=True)
    finished = 0

    def finish(p, data):
        nonlocal finished
        row = study.finish(p, data)
        finished += 1
        bar.update(1)
        bar.write(f"[{finished}/{len(todo)}] {point_line(p, row)}", file=stream)
        stream.flush()

    try:
        with dask_client(workers, scheduler, study.closing) as client:
            _schedule(client, sorted(todo, key=lambda p: -p.cost), study.spec, finish, tasks,
                      None if scheduler else workers)
    except KeyboardInterrupt:
        bar.close()
        stream.write(f"\n{study.kind}: {finished} of {len(todo)} points computed before the interrupt, "
                     f"their folders and {study.kind}'s tables kept: run the same command again to compute "
                     "the rest\n")
        study.save()
        raise
    bar.close()


def _schedule(client, order: list, spec, finish, tasks, workers: int | None) -> None:
    """Submit the points of ``order`` (largest first) to ``client``, each's solve then its
    files (``tasks``), at most one task per thread (``workers``, or the cluster's threads)."""
    solve, write = tasks
    done_queue: queue.Queue = queue.Queue()
    ready = [((i, 0), i, None) for i in range(len(order))]     # (priority, point, its solve's result)
    running: dict = {}
    tag = uuid.uuid4().hex[:8]
    while ready or running:
        interrupt.check()
        threads = workers or max(1, sum(client.nthreads().values()))
        while ready and len(running) < threads:
            _, i, solved = heapq.heappop(ready)
            p = order[i]
            if solved is None:
                future = client.submit(solve, spec(p), key=f"memwing-solve-{p.name}-{tag}", pure=False, retries=0)
            else:
                future = client.submit(write, solved, spec(p), key=f"memwing-files-{p.name}-{tag}", pure=False,
                                       retries=0)
            running[future.key] = (i, solved is None, future)
            future.add_done_callback(done_queue.put)
        try:
            future = done_queue.get(timeout=0.25)
        except queue.Empty:
            continue
        if future.key not in running:
            continue
        i, solving, _ = running.pop(future.key)
        outcome = _outcome(future)
        if outcome.get("died"):
            interrupt.check()        # killed with its client (SIGTERM to the group): not a failed point
        if not solving or outcome.get("result") is None:       # done, or it failed: its row says why
            finish(order[i], outcome.get("row", outcome) if solving else outcome)
        else:
            heapq.heappush(ready, ((i + threads, 1), i, outcome))
        del future, outcome


def _outcome(future) -> dict:
    """A finished future's result, or a row with the error that ended it (a worker that died)."""
    try:
        return future.result()
    except Exception as exc:
        from distributed import KilledWorker

        if isinstance(exc, KilledWorker):
            return {"error": f"the worker process running it died (a crash, or out of memory): {error_text(exc)}",
                    "converged": False, "died": True}
        return {"error": error_text(exc), "converged": False}


def point_line(p: Point, row: dict) -> str:
    values = " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.values.items())
    if row["error"] and not row.get("run_id"):
        return f"{values}: failed: {row['error']}"
    coefficients = " ".join(f"{k}={row[k]:.6g}" for k in ("CL", "CDi", "CM_le") if row.get(k) is not None)
    state = "converged" if row["converged"] else "NOT converged"
    return (f"{values}: {coefficients} {state}, {row.get('n_implicit_iterations')} implicit iterations "
            f"({row['wall_time_s']:.1f} s)")
