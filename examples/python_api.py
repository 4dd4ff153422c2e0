"""memwing from Python: a wing of your own (a case file) at three angles of attack, a
variant built in Python, and the command's result files.

    python examples/python_api.py [OUT]        # OUT defaults to results/python-api
"""

import sys
from dataclasses import replace
from pathlib import Path

import orchestrator
from memwing import cases

HERE = Path(__file__).resolve().parent
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("results") / "python-api"

# a case file, with keys overridden as `memwing run FILE --set KEY=VALUE` would
wing = HERE / "wings" / "tapered_swept.toml"
for alpha in (4.0, 8.0, 12.0):
    result = orchestrator.run(wing, mesh=(6, 6), overrides={"flow.alpha_deg": alpha})
    print(f"alpha {alpha:4.1f} deg: CL {result.CL:.5f}  CDi {result.CDi:.5f}  CM_le {result.CM_le:.5f}  "
          f"({result.n_implicit_iterations} implicit iterations)")

# the arrays: shape, the aero model's pressures, the convergence path, the wrinkle states
print("largest deflection", float(abs(result.displacement[:, 2]).max()), "m;",
      "mean dp", float(result.dp.mean()), "Pa;", len(result.history), "exchanges;",
      "wrinkled Gauss points", int((result.gauss.state == 1).sum()))

# a Case is plain data: change it in Python and run it the same way
case, solver = cases.load(wing, {"mesh.nc": 6, "mesh.ns": 6})
stiffer = orchestrator.run(replace(case, name="tapered-swept-stiff", E=4 * case.E, Pi1=case.Pi1 * 4 ** (1 / 3)),
                      **solver)
print(f"four times stiffer: CL {stiffer.CL:.5f}")

# the files `memwing run` writes (results.json, loads.csv, shape.vtu, figures, ...)
print("files in", stiffer.write(out))
