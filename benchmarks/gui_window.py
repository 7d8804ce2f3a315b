"""Start-up and file-open times of the desktop application; prints a table.

    xvfb-run -a python benchmarks/gui_window.py [--targets nefertiti demosthenes ...]

Measures, each in a fresh process where it matters:
- ``faceapp --help`` (the CLI must stay fast: no heavy imports);
- window start: process start to the main window shown with the template rendered;
- per shared target: the blocking part of File > Open (read + first render) and the time
  until the background description (parts, holes, orientation) has arrived.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

WINDOW_START = r"""
import json, time
start = time.perf_counter()
from faceapp.gui.app import create_application
app = create_application()
from faceapp.gui.main_window import MainWindow
window = MainWindow()
window.show()
app.processEvents()
window.viewport.render()
app.processEvents()
shown = time.perf_counter() - start
window.close()
print(json.dumps({"shown": shown}))
"""

FILE_OPEN = r"""
import json, sys, time
from PySide6.QtTest import QTest
from faceapp.gui.app import create_application
app = create_application()
from faceapp.gui.main_window import MainWindow
window = MainWindow()
window.show()
app.processEvents()
start = time.perf_counter()
ok = window.open_file(sys.argv[1])
app.processEvents()
blocking = time.perf_counter() - start
while window._describe_worker is not None and time.perf_counter() - start < 120:
    QTest.qWait(20)
described = time.perf_counter() - start
print(json.dumps({"ok": ok, "blocking": blocking, "described": described,
                  "vertices": window.target.mesh.n_vertices if ok else 0,
                  "facing": window.target_labels["facing"].text()}))
window.close()
"""


def run_python(code: str, *args: str) -> tuple[dict, float]:
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                            timeout=300)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(result.stderr.strip().splitlines()[-1] if result.stderr.strip() else "failed")
    return json.loads(result.stdout.strip().splitlines()[-1]), wall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", nargs="*",
                        default=["demosthenes", "old-man-max", "walt-head", "nefertiti", "mediapipe-canonical"])
    parser.add_argument("--repeat", type=int, default=3, help="window starts to time (best is shown)")
    args = parser.parse_args()
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise SystemExit("needs a display: run it as  xvfb-run -a python benchmarks/gui_window.py")

    import faceapp

    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "faceapp", "--help"], capture_output=True, check=True)
    help_time = time.perf_counter() - start

    starts = [run_python(WINDOW_START) for _ in range(args.repeat)]
    print(f"{'measure':44} {'seconds':>8}")
    print(f"{'faceapp --help (process)':44} {help_time:8.2f}")
    print(f"{'window shown, template rendered (in-process)':44} {min(s['shown'] for s, _ in starts):8.2f}")
    print(f"{'window start, whole process incl. exit':44} {min(w for _, w in starts):8.2f}")
    print()
    print(f"{'target':22} {'vertices':>9} {'open (blocking)':>16} {'described':>10}  facing")
    for name in args.targets:
        folder = faceapp.shared_data_dir() / "targets" / name
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".obj", ".ply", ".stl", ".glb"))
        result, _ = run_python(FILE_OPEN, str(files[0]))
        print(f"{name:22} {result['vertices']:9,} {result['blocking']:16.2f} {result['described']:10.2f}"
              f"  {result['facing']}")
    print(f"\n{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (other work slows every figure)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
