"""Time and peak memory of the whole job (`faceapp run`) on a scan made ever denser.

    python benchmarks/large_target.py [--target nefertiti] [--levels 0,1,2,3] [--export shapes,glb]

A shared scan with a hand-checked landmark file (``tests/data/landmarks/<target>.json``) is
split by midpoint subdivision (every triangle into four; the surface, and so the landmarks,
stay where they are) ``level`` times: nefertiti's 50k vertices become 200k, 800k and 3.2M,
what photogrammetry gives. Each size runs ``faceapp run --export ...`` in a fresh process, which
reports its own peak resident memory. One table: vertices, the report's stage times, the
total, the peak memory and the size of what was written. Level 3 writes about 20 GB of
per-shape PLYs (123 shapes and AUs of 3.2M vertices) into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("load", "index", "nonrigid_coarse", "nonrigid_dense", "metrics", "transfer", "unfold", "mapping", "quality",
          "export")


def dense_copy(target: str, level: int, folder: Path) -> Path:
    """The target's mesh subdivided ``level`` times, as binary PLY in ``folder``."""
    import trimesh

    from faceapp import shared_data_dir
    from faceapp.core.mesh import Mesh
    from faceapp.io.meshes import load_mesh, save_mesh

    source = next(p for p in sorted((shared_data_dir() / "targets" / target).iterdir())
                  if p.suffix.lower() in (".obj", ".ply", ".stl", ".off"))
    mesh = load_mesh(source).mesh
    vertices, triangles = mesh.vertices, mesh.triangles
    for _ in range(level):
        vertices, triangles = trimesh.remesh.subdivide(vertices, triangles)
    path = folder / f"{target}_x{4 ** level}.ply"
    save_mesh(Mesh.from_triangles(vertices, triangles), path, binary=True)
    return path


def run_one(argv) -> int:
    """In the child process: run the job, then print the report's timings and the peak memory."""
    from faceapp.cli.main import main

    path, landmarks, out, export = argv
    started = time.perf_counter()
    code = main(["run", path, "--landmarks", landmarks, "--out", out, "--export", export])
    wall = time.perf_counter() - started
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024      # Linux: kilobytes
    print(json.dumps({"code": code, "wall": wall, "peak": peak}))
    return 0


def folder_size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", default="nefertiti")
    parser.add_argument("--levels", default="0,1,2,3", help="subdivision levels, comma separated")
    parser.add_argument("--export", default="shapes,glb")
    parser.add_argument("--one", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        return run_one(args.one)
    landmarks = ROOT / "tests" / "data" / "landmarks" / f"{args.target}.json"
    print(f"{'vertices':>9} " + " ".join(f"{s[:8]:>8}" for s in STAGES)
          + f" {'total s':>8} {'wall s':>7} {'peak GB':>8} {'out GB':>7}  status", flush=True)
    for level in (int(x) for x in args.levels.split(",")):
        with tempfile.TemporaryDirectory() as scratch:
            folder = Path(scratch)
            path = dense_copy(args.target, level, folder)
            out = folder / "out"
            child = subprocess.run([sys.executable, __file__, "--one", str(path), str(landmarks), str(out), args.export],
                                   capture_output=True, text=True)
            result = json.loads(child.stdout.strip().splitlines()[-1]) if child.returncode == 0 else None
            report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
            timings = report.get("timings_s", {})
            vertices = report.get("target", {}).get("vertices", "-")
            cells = " ".join(f"{timings[s]:8.2f}" if s in timings else f"{'-':>8}" for s in STAGES)
            if result is None:
                print(f"{vertices!s:>9} {cells}  failed (exit {child.returncode}): "
                      f"{child.stderr.strip().splitlines()[-1:] or ''}", flush=True)
                continue
            print(f"{vertices:>9} {cells} {timings.get('total', float('nan')):8.1f} {result['wall']:7.1f} "
                  f"{result['peak'] / 1e9:8.2f} {folder_size(out) / 1e9:7.2f}  "
                  f"{'ok' if result['code'] == 0 else 'exit %d' % result['code']}", flush=True)
    print("times in seconds from report.json (index .. dense: the registration; metrics: its fit errors); "
          "wall: the whole command in its process; peak: that process's peak resident memory")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
