"""memwing: membrane wing aeroelasticity after Smith & Shyy. This package is the library:
the membrane, the wrinkle law, the vortex lattice and the velocity-stepping master over any
two participants; running a case through the FMUs is ``orchestrator.run``."""
