"""Desktop application speed against issue 6's goals; prints a table (reports, never asserts).

    xvfb-run -a -s "-screen 0 1600x1000x24" python benchmarks/gui.py [--target nefertiti] [--repeat 3]

Measures:
- window open: a fresh process from its start (imports included) to the main window shown and
  rendered, median of ``--repeat`` runs (goal < 3 s);
- landmark click: a real mouse click on the viewport at the screen position of each of the
  44 hand-checked landmarks of the target (tests/data/landmarks) until the landmark is placed
  and drawn (goal < 50 ms);
- scrubbing: after a real fit and expression transfer on the target (its hand-checked
  landmarks), the frame rate of dragging the timeline's scrubber over the happiness clip
  (the scrubber held down as a mouse drag holds it, so frames draw the playback proxy; every
  scrubber step is a frame request; the throttle draws the newest), the time from releasing
  the scrubber to the full-resolution frame drawn, and the cost of one drawn frame, proxy and
  full, split into evaluation (shapes + AUs, indirect), normals and render
  (goal >= 30 fps at 50k vertices).

The renderer is whatever OpenGL the display gives: under Xvfb that is Mesa's software
rasteriser (llvmpipe) on the CPU, which is what the figures below measure; a GPU draws the
same frames in a few milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

WINDOW_OPEN = r"""
import json, time
start = time.perf_counter()
from faceapp.gui.app import create_application
app = create_application()
from faceapp.gui.main_window import MainWindow
window = MainWindow(recovery_dir=__import__("tempfile").mkdtemp())
window.show()
app.processEvents()
window.viewport.render()
app.processEvents()
print(json.dumps({"shown": time.perf_counter() - start}))
window.close()
"""


def window_open(repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        out = subprocess.run([sys.executable, "-c", WINDOW_OPEN], capture_output=True, text=True, cwd=ROOT,
                             env=dict(os.environ, QT_API="pyside6"), timeout=300)
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
        if not line:
            raise SystemExit(f"window start failed: {out.stderr[-2000:]}")
        times.append(json.loads(line[-1])["shown"])
    return times


def wait_until(predicate, timeout: float) -> None:
    """Run a real event loop until ``predicate()`` (:func:`faceapp.gui.workers.wait_until`)."""
    from faceapp.gui.workers import wait_until as wait_in_event_loop

    if not wait_in_event_loop(predicate, timeout):
        raise SystemExit("timed out")


def in_window(target: str) -> dict:
    """Click, fit and scrubbing measurements in one window on the shared ``target``."""
    import tempfile

    import numpy as np
    from PySide6.QtCore import QPoint, Qt
    from PySide6.QtTest import QTest

    import faceapp
    from faceapp.gui.app import create_application

    create_application()
    from faceapp.gui.main_window import MainWindow
    from faceapp.gui.picking import world_to_widget

    folder = faceapp.shared_data_dir() / "targets" / target
    path = next(p for p in folder.iterdir() if p.suffix.lower() in (".obj", ".ply", ".stl", ".off"))
    truth_file = ROOT / "tests" / "data" / "landmarks" / f"{target}.json"
    truth = {e["name"]: np.array(e["position"]) for e in json.loads(truth_file.read_text())["landmarks"]}
    window = MainWindow(recovery_dir=tempfile.mkdtemp())
    window.resize(1380, 860)
    window.show()
    QTest.qWaitForWindowExposed(window)
    out = {"vertices": 0}
    try:
        assert window.open_file(path)
        out["vertices"] = window.target.mesh.n_vertices
        wait_until(lambda: window.target_axes is not None, 120)
        window.select_step("landmarks")
        window.viewport.camera.zoom(1.8)
        window.viewport.render()
        clicks = []
        for name in window.project.landmarks.names:
            xy = world_to_widget(window.viewport, truth[name][None])[0]
            QTest.mouseClick(window.viewport, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                             QPoint(int(round(xy[0])), int(round(xy[1]))))
            if window.landmarking.last_click_seconds is not None:
                clicks.append(window.landmarking.last_click_seconds)
            window.landmarking.last_click_seconds = None
        out["clicks"] = clicks
        out["overlay_only"] = window.scene.overlay.fast_renders
        out["placed"] = len(window.project.landmarks.placed())

        window.select_step("fit")
        started = time.perf_counter()
        assert window.fit_panel.run()
        wait_until(lambda: not window.fit_panel.running, 600)
        out["fit_seconds"] = time.perf_counter() - started
        out["fit_steps"], out["fit_drawn"] = window.fit_panel.steps_seen, window.fit_panel.frames_drawn
        wait_until(lambda: window.project.expression_deltas is not None, 600)
        out["fit_and_transfer_seconds"] = time.perf_counter() - started
        out["shapes"] = len(window.project.expression_names)

        window.select_step("animate")
        window.timeline_bar.clip_combo.setCurrentText("happiness")
        clip = window.project.clips["happiness"]
        scrubber, throttle = window.timeline_bar.scrubber, window.timeline_bar.throttle
        from PySide6.QtWidgets import QApplication

        animator, scene = window.animator, window.scene
        out["proxy_vertices"] = animator.proxy.n_vertices if animator.proxy is not None else 0
        out["proxy_triangles"] = len(animator.proxy.triangles) if animator.proxy is not None else 0
        drawn0 = throttle.calls
        scrubber.setSliderDown(True)  # what a mouse press on the handle does
        started = time.perf_counter()
        sweeps = 4
        for sweep in range(sweeps):  # a user dragging back and forth: one value per mouse move
            values = range(clip.frames) if sweep % 2 == 0 else range(clip.frames - 1, -1, -1)
            for value in values:
                scrubber.setValue(value)
                QApplication.processEvents()
        wait_until(lambda: not throttle._timer.isActive(), 30)
        elapsed = time.perf_counter() - started
        out["scrub_proxy_shown"] = scene.proxy_shown
        out["scrub_requests"] = sweeps * clip.frames
        out["scrub_drawn"] = throttle.calls - drawn0
        out["scrub_seconds"] = elapsed
        released = time.perf_counter()
        scrubber.setSliderDown(False)  # the release: the full-resolution frame
        wait_until(lambda: not scene.proxy_shown and not throttle._timer.isActive(), 30)
        out["release_seconds"] = time.perf_counter() - released
        # one drawn frame, split (full resolution and proxy)
        for kind in ("full", "proxy"):
            evaluate, normals, render = [], [], []
            if kind == "proxy" and animator.proxy is None:
                out[kind] = None
                continue
            for frame in range(clip.frames):
                t0 = time.perf_counter()
                if kind == "full":
                    vertices = animator.clip_frame(clip, frame)
                    t1 = time.perf_counter()
                    scene.set_target_vertices(vertices, render=False)
                else:
                    vertices = animator.clip_frame(clip, frame, proxy=True)
                    t1 = time.perf_counter()
                    scene.set_proxy_vertices(animator.proxy, vertices, render=False)
                t2 = time.perf_counter()
                window.viewport.render()
                t3 = time.perf_counter()
                evaluate.append(t1 - t0)
                normals.append(t2 - t1)
                render.append(t3 - t2)
            out[kind] = (evaluate, normals, render)
        scene.reset_target_vertices()
    finally:
        window.project.mark_saved()
        window.close()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", default="nefertiti", help="shared target with a hand-checked landmark file")
    parser.add_argument("--repeat", type=int, default=3, help="window-open runs")
    args = parser.parse_args(argv)
    os.environ.setdefault("QT_API", "pyside6")
    opened = window_open(args.repeat)
    result = in_window(args.target)
    ms = lambda values: 1000 * statistics.median(values)  # noqa: E731
    rows = [
        ("window open (fresh process, median)", f"{statistics.median(opened):.2f} s", "< 3 s",
         ", ".join(f"{t:.2f}" for t in opened)),
        ("landmark click -> drawn (median)", f"{ms(result['clicks']):.0f} ms", "< 50 ms",
         f"p95 {1000 * sorted(result['clicks'])[int(0.95 * (len(result['clicks']) - 1))]:.0f} ms, "
         f"{result['placed']}/44 placed; {result['overlay_only']} renders redrew the landmark layer only"),
        ("scrubbing (drag), drawn frames per second", f"{result['scrub_drawn'] / result['scrub_seconds']:.1f} fps",
         ">= 30 fps", f"{result['scrub_drawn']} of {result['scrub_requests']} requests drawn in "
                      f"{result['scrub_seconds']:.2f} s; "
                      + (f"proxy {result['proxy_vertices']:,} vertices / {result['proxy_triangles']:,} triangles"
                         if result["proxy_vertices"] else "no proxy (full resolution)")),
        ("scrubber released -> full frame drawn", f"{1000 * result['release_seconds']:.0f} ms", "", ""),
    ]
    for kind in ("proxy", "full"):
        if result[kind] is None:
            continue
        evaluate, normals, render = result[kind]
        frame = [a + b + c for a, b, c in zip(evaluate, normals, render)]
        rows += [
            (f"one {kind} frame: evaluate", f"{ms(evaluate):.1f} ms", "", f"{result['shapes']} shapes and AUs"),
            (f"one {kind} frame: points + normals", f"{ms(normals):.1f} ms", "", ""),
            (f"one {kind} frame: render", f"{ms(render):.1f} ms", "", "software OpenGL under Xvfb"),
            (f"one {kind} frame: total", f"{ms(frame):.1f} ms", "", f"= {1000 / ms(frame):.1f} fps"),
        ]
    rows += [
        ("fit in the window (worker)", f"{result['fit_seconds']:.1f} s", "",
         f"{result['fit_steps']} iterations, {result['fit_drawn']} drawn"),
        ("fit + expression transfer", f"{result['fit_and_transfer_seconds']:.1f} s", "", ""),
    ]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"target {args.target}: {result['vertices']:,} vertices; load average {load:.1f} on {os.cpu_count()} cores")
    width = max(len(r[0]) for r in rows)
    print(f"{'measure':{width}}  {'value':>10}  {'goal':>9}  notes")
    for name, value, goal, note in rows:
        print(f"{name:{width}}  {value:>10}  {goal:>9}  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
