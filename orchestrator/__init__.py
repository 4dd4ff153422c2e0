"""memwing's master and its faces: the Python API (``orchestrator.run``, a case through the
FMUs to a :class:`~orchestrator.result.Result`) and the ``memwing`` command (orchestrator.cli).

    import orchestrator
    result = orchestrator.run("sail", mesh=(16, 16))
    print(result.CL, result.CDi, result.CM_le)
"""

__all__ = ["run", "Result", "CouplingError"]


def __getattr__(name):
    """The API's names, imported on first use (a process that only loads an FMU needs none)."""
    if name == "run":
        from .api import run

        return run
    if name == "Result":
        from .result import Result

        return Result
    if name == "CouplingError":
        from memwing.exchange import CouplingError

        return CouplingError
    raise AttributeError(f"module 'orchestrator' has no attribute {name!r}")
