"""memwing: membrane wing aeroelasticity after Smith & Shyy."""


def run(case_or_file, mesh=None, aero=None, **options):
    """Run a case (a :class:`memwing.cases.Case`, a case file or a paper case's name)
    through the FMUs and return its result: see :func:`orchestrator.api.run`."""
    from orchestrator.api import run as run_case

    return run_case(case_or_file, mesh, aero, **options)
