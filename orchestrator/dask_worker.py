"""Preload of the worker processes of memwing's local Dask cluster (orchestrator/sweep.py).

The workers share the terminal's process group, so a Ctrl-C reaches them too; they ignore
it and the client stops them (a SIGINT inside an FMU's Python code would be fmi2Fatal, and
a worker that stops itself is a crash to the scheduler). BLAS is limited to one thread: a
worker runs one point at a time on one core. pythonfmu's builder is imported before any FMU
is loaded (orchestrator.sweep.pythonfmu_first).
"""

import signal


def dask_setup(worker) -> None:
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:                 # not the main thread: leave the handler as it is
        pass
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
    from orchestrator.study_points import pythonfmu_first

    pythonfmu_first()
