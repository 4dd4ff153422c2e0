"""Table 1 extended: CL, CDi, CM_le on a sequence of square lattices, the observed order of
convergence and the Richardson-extrapolated values from the three finest meshes.

    python benchmarks/mesh_convergence.py --case sail [--meshes 10x10,16x16,...] [--rows robust.json]

Each mesh is a whole `memwing run` with default settings (as in bench_robustness.py);
``--rows`` takes the converged rows of an earlier bench_robustness.py --json run instead of
running those meshes again. The mesh size is h = 1/n for an n x n lattice.
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_robustness import run_one  # noqa: E402

from memwing.richardson import richardson  # noqa: E402

KEYS = ("CL", "CDi", "CM_le")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="sail")
    ap.add_argument("--meshes", default="10x10,16x16,24x24,32x32,40x40,48x48,64x64")
    ap.add_argument("--rows", type=Path, help="converged rows of bench_robustness.py --json")
    ap.add_argument("--fmu-dir", type=Path, default=Path("fmu-build"))
    args = ap.parse_args()
    meshes = args.meshes.split(",")
    known = {}
    if args.rows:
        known = {r["mesh"]: r for r in json.loads(args.rows.read_text())
                 if r["case"] == args.case and not r["options"] and r.get("converged")}
    out = Path(tempfile.mkdtemp(prefix="memwing-mesh-"))
    rows = []
    print(f"{args.case}: {'mesh':<7} {'elements':>8} " + " ".join(f"{k:>10}" for k in KEYS) + f" {'impl':>5}")
    for mesh in meshes:
        row = known.get(mesh) or run_one(args.case, mesh, [], out, args.fmu_dir)
        if not row.get("converged"):
            print(f"  {mesh:<7} not converged: {row.get('error', '')}")
            continue
        nc, ns = map(int, mesh.split("x"))
        rows.append((nc, row))
        print(f"  {mesh:<7} {nc * ns:>8} " + " ".join(f"{row[k]:10.5f}" for k in KEYS)
              + f" {row['n_implicit_iterations']:>5}")
    if len(rows) < 3:
        print("fewer than three converged meshes: no order")
        return 1
    finest = rows[-3:]
    h = [1.0 / n for n, _ in finest]
    print(f"from the three finest ({', '.join(r['mesh'] for _, r in finest)}):")
    for k in KEYS:
        try:
            e = richardson(h, [r[k] for _, r in finest])
        except ValueError as exc:
            print(f"  {k:<6} {exc}")
            continue
        note = "  (oscillatory: not in the asymptotic range)" if e.oscillatory else ""
        print(f"  {k:<6} observed order {e.order:5.2f}, Richardson {e.extrapolated:.5f}, "
              f"GCI fine {100 * e.gci_fine:.2f} %{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
