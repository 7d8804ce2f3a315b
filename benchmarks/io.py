"""Load time of every shared target and the ICT neutral, per reader, and the orientation estimate.

    python benchmarks/io.py [--repeat 3]

Prints one table: for each file, its counts, the best-of-N time to load the OBJ, then to
load it again after writing it as binary PLY, binary STL, GLB and binary VTK (the write is
not timed), and the time of the orientation estimate.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import faceapp
from faceapp.core.orientation import estimate_orientation
from faceapp.io.meshes import load_mesh, save_mesh

FORMATS = (("ply", {"binary": True}), ("stl", {"binary": True}), ("glb", {}), ("vtk", {"binary": True}))


def best_time(function, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    data = faceapp.shared_data_dir()
    files = sorted((data / "targets").glob("*/*.obj"))
    files.append(data / "ict-facekit" / "FaceXModel" / "generic_neutral_mesh.obj")
    header = f"{'file':<28}{'vertices':>9}{'faces':>8}{'obj s':>8}" + "".join(f"{f + ' s':>8}" for f, _ in FORMATS)
    print(header + f"{'orient s':>10}  up/forward")
    with tempfile.TemporaryDirectory() as folder:
        for path in files:
            mesh = load_mesh(path).mesh
            row = f"{path.name[:27]:<28}{mesh.n_vertices:>9}{mesh.n_faces:>8}"
            row += f"{best_time(lambda: load_mesh(path), args.repeat):>8.3f}"
            for fmt, options in FORMATS:
                copy = Path(folder) / f"copy.{fmt}"
                save_mesh(mesh, copy, **options)
                row += f"{best_time(lambda: load_mesh(copy), args.repeat):>8.3f}"
            found = None

            def orient():
                nonlocal found
                found = estimate_orientation(mesh.vertices, mesh.triangles)

            row += f"{best_time(orient, 1):>10.3f}  {found.up_axis}/{found.forward_axis}"
            print(row, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
