"""Animation and export speed: glb export, per-frame evaluation (scrubbing), the demo target's exports.

    python benchmarks/animation.py               # real transferred shapes (registers 2 targets first)
    python benchmarks/animation.py --quick       # skip the video renders
    python benchmarks/animation.py --synthetic   # synthetic deltas instead (no registration)

Targets and deltas:
* 50k target: the nefertiti bust (49,971 vertices, 99,938 triangles) from ../shared/data,
  registered with its landmark file (tests/data/landmarks), every source shape and AU
  transferred and mapped onto it (``faceapp run``'s shapes: 55 + 68 = 123); the glb is timed
  with all 123 and with the 55 source shapes;
* the demo target (Demosthenes, resources/demo, its landmark file), lips and lids cut open as
  ``faceapp demo`` does, with its real 123 shapes for the full export job (glb, OBJ+PLY frames,
  MP4, curves) of the six emotion clips (30 frames at 24 fps);
* evaluation: the real nefertiti deltas, and the same subsampled to 10k vertices and tiled to
  1M (the moving fraction and shape count kept), one frame into a preallocated output, with
  all weights non-zero and with the weights of the six emotion clips (as when scrubbing).
``--synthetic``: 55 synthetic shapes, each moving a smooth patch of 5-30 % of the vertices,
plus the worst case where every vertex moves in every shape (the earlier measurements).
Goals: glb <= 5 s for 50k vertices with all shapes and six clips; evaluation >= 60 fps at 50k.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import faceapp
from faceapp.core.animation import BlendshapeEvaluator
from faceapp.io.emotions import load_emotions
from faceapp.io.meshes import load_mesh
from faceapp.io.template import load_template
from faceapp.pipeline.export import EXPORT_FORMATS, clip_shape_weights, export_animation


def patch_deltas(vertices: np.ndarray, k: int, seed: int = 0, dense: bool = False,
                 region: float = 1.0) -> np.ndarray:
    """(k, N, 3) float32 synthetic shape deltas of the right size and sparsity.

    Shape j moves a smooth patch (5-30 % of the vertices of the region) by up to 2 % of the
    size; the region is the ``region`` fraction of the vertices nearest one point (a face on a
    whole head: its back, neck and eyeballs never move). ``dense``: every vertex moves in
    every shape (the worst case).
    """
    rng = np.random.default_rng(seed)
    size = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    deltas = np.zeros((k, len(vertices), 3), np.float32)
    inside = np.arange(len(vertices))
    if region < 1.0:
        distance = np.linalg.norm(vertices - vertices[rng.integers(len(vertices))], axis=1)
        inside = np.flatnonzero(distance <= np.quantile(distance, region))
    points = vertices[inside]
    for j in range(k):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        if dense:
            weight = 0.5 + 0.5 * np.sin(points @ rng.normal(size=3) / size * 6.0)
        else:
            centre = points[rng.integers(len(points))]
            distance = np.linalg.norm(points - centre, axis=1)
            radius = np.quantile(distance, rng.uniform(0.05, 0.30))
            weight = np.clip(1.0 - distance / radius, 0.0, None) ** 2
        deltas[j][inside] = (0.02 * size * weight)[:, None] * direction
    return deltas


def real_shapes(target_path, landmarks_path, cut: bool = False):
    """(target mesh (cut when asked), shape names, (k, N, 3) float32 deltas): every source shape
    and AU transferred onto a registered target, as ``faceapp run`` computes them."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.pipeline.register import run_registration
    from faceapp.pipeline.transfer import cut_target_openings, transfer_to_target

    template = load_template()
    mesh = load_mesh(target_path).mesh
    landmarks = read_landmarks(landmarks_path, known_names=template.landmark_names)
    result = run_registration(mesh, landmarks, None, template).result
    sides = None
    if cut:
        opened = cut_target_openings(mesh, result.dense, template, face_size=result.face_size)
        mesh, sides = opened.mesh, opened.sides
    transfer = transfer_to_target(mesh, result.dense, template, face_size=result.face_size, quality=False,
                                  target_sides=sides)
    return mesh, list(transfer.names), transfer.target_deltas


def resized_deltas(deltas: np.ndarray, n: int, seed: int = 4) -> np.ndarray:
    """(k, n, 3) float32: real deltas subsampled (n < N) or tiled (n > N) to n vertices."""
    rng = np.random.default_rng(seed)
    count = deltas.shape[1]
    index = rng.choice(count, n, replace=False) if n <= count else np.resize(rng.permutation(count), n)
    return np.ascontiguousarray(deltas[:, index])


def clip_weights(shape_names):
    clips = load_emotions()
    return clips, {name: clip_shape_weights(clip, shape_names) for name, clip in clips.items()}


def time_best(function, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def bench_glb(rows, mesh, shape_names, animations, real=None):
    from faceapp.io.export_gltf import build_glb

    cases = (("sparse patches", False), ("every vertex moves", True)) if real is None else real
    for label, dense in cases:
        if isinstance(dense, tuple):
            shape_names, deltas, animations = dense
        else:
            deltas = patch_deltas(mesh.vertices, len(shape_names), seed=1, dense=dense)
        with tempfile.TemporaryDirectory() as folder:
            from faceapp.io.export_gltf import write_glb

            path = Path(folder) / "face.glb"
            seconds = time_best(lambda: write_glb(path, mesh, shape_names, deltas, animations), 3)
            size = path.stat().st_size
        build = time_best(lambda: build_glb(mesh, shape_names, deltas, animations), 1)
        rows.append((f"glb export, 50k target, {len(shape_names)} shapes, 6 clips ({label})",
                     f"{seconds:.2f} s", f"{size / 1e6:.1f} MB; build only {build:.2f} s; goal <= 5 s"))


def bench_evaluation(rows, shape_names, clip_tracks, nefertiti, real_deltas=None):
    rng = np.random.default_rng(2)
    clip_frames = np.concatenate([w for _, w in clip_tracks.values()])
    active = (clip_frames != 0).sum(axis=1)
    all_weights = rng.uniform(0.1, 1.0, len(shape_names))
    for label, n in (("10k", 10_000), ("50k", nefertiti.n_vertices), ("1M", 1_000_000)):
        neutral = nefertiti.vertices if n == nefertiti.n_vertices else rng.normal(size=(n, 3))
        if real_deltas is not None:
            moving = float((np.abs(real_deltas).max(axis=(0, 2)) > 0).mean())
            cases = ((f"real transferred shapes ({100 * moving:.0f} % of the vertices move)",
                      lambda: resized_deltas(real_deltas, n)),)
        else:
            cases = (("every vertex moves", lambda: patch_deltas(neutral, len(shape_names), seed=5, dense=True)),
                     ("a face region of 40 % moves", lambda: patch_deltas(neutral, len(shape_names), seed=5,
                                                                          region=0.4)))
        for case, make in cases:
            evaluator = BlendshapeEvaluator(neutral, make())
            out = np.empty((n, 3), np.float32)
            repeats = 5 if n >= 1_000_000 else 40
            dense = time_best(lambda: evaluator.frame(all_weights, out=out), repeats)
            step = max(1, len(clip_frames) // (20 if n >= 1_000_000 else 180))
            start = time.perf_counter()
            for row in clip_frames[::step]:
                evaluator.frame(row, out=out)
            per_frame = (time.perf_counter() - start) / len(clip_frames[::step])
            goal = "; goal >= 60 fps" if label == "50k" else ""
            rows.append((f"evaluate a frame, {label} vertices, {case}, all {len(shape_names)} shapes active",
                         f"{1 / dense:.0f} fps", f"{dense * 1e3:.2f} ms/frame{goal}"))
            rows.append((f"evaluate a frame, {label} vertices, {case}, emotion clips "
                         f"({active.min()}-{active.max()} shapes active)",
                         f"{1 / per_frame:.0f} fps", f"{per_frame * 1e3:.2f} ms/frame{goal}"))
            del evaluator


def bench_demo(rows, shape_names, quick: bool, real: bool = False):
    if real:
        demo, shape_names, deltas = real_shapes(faceapp.resources_dir() / "demo" / "demosthenes.obj",
                                                faceapp.resources_dir() / "demo" / "demosthenes_landmarks.json",
                                                cut=True)
    else:
        demo = load_mesh(faceapp.resources_dir() / "demo" / "demosthenes.obj").mesh
        deltas = patch_deltas(demo.vertices, len(shape_names), seed=3)
    clips = load_emotions()
    formats = [f for f in EXPORT_FORMATS if not (quick and f == "video")]
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        result = export_animation(demo, shape_names, deltas, clips, Path(folder) / "out", formats,
                                  video_size=(360, 360))
        total = time.perf_counter() - start
    for name in ("evaluate", *formats):
        rows.append((f"demo target ({demo.n_vertices} vertices, {len(shape_names)} shapes), 6 clips x 30 frames: {name}",
                     f"{result.seconds[name]:.2f} s", ""))
    rows.append((f"demo target: whole export job ({', '.join(formats)})", f"{total:.2f} s", ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the video renders")
    parser.add_argument("--synthetic", action="store_true", help="synthetic deltas (no registration)")
    args = parser.parse_args(argv)
    shape_names = load_template().coarse.shape_names
    nefertiti_path = faceapp.shared_data_dir() / "targets" / "nefertiti" / "nefertiti.obj"
    nefertiti = load_mesh(nefertiti_path).mesh
    clips, tracks = clip_weights(shape_names)
    rows: list[tuple[str, str, str]] = []
    if args.synthetic:
        bench_glb(rows, nefertiti, shape_names, tracks)
        bench_evaluation(rows, shape_names, tracks, nefertiti)
    else:
        landmarks = Path(__file__).resolve().parent.parent / "tests" / "data" / "landmarks" / "nefertiti.json"
        mesh, names, deltas = real_shapes(nefertiti_path, landmarks)
        _, all_tracks = clip_weights(names)
        source = [names.index(n) for n in shape_names]
        bench_glb(rows, mesh, names, all_tracks, real=(
            (f"real: every shape and AU ({len(names)})", (names, deltas, all_tracks)),
            (f"real: the {len(shape_names)} source shapes", (list(shape_names), deltas[source], tracks))))
        bench_evaluation(rows, shape_names, tracks, mesh, real_deltas=deltas[source])
    bench_demo(rows, shape_names, args.quick, real=not args.synthetic)
    load = os.getloadavg()
    rows.append(("machine load average over 1 / 5 / 15 minutes (cores: %d)" % os.cpu_count(),
                 f"{load[0]:.1f}", f"{load[1]:.1f} / {load[2]:.1f}; figures are noisy when this exceeds the cores"))
    width = max(len(r[0]) for r in rows)
    print(f"{'measurement':<{width}}  {'result':>10}  notes")
    for what, result, notes in rows:
        print(f"{what:<{width}}  {result:>10}  {notes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
