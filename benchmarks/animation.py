"""Animation and export speed: glb export, per-frame evaluation (scrubbing), the demo target's exports.

    python benchmarks/animation.py            # everything (video at 360x360)
    python benchmarks/animation.py --quick    # skip the video renders

Targets and deltas (until the transfer part provides real ones, the lead reruns with those):
* 50k target: the nefertiti bust (49,971 vertices, 99,938 triangles) from ../shared/data with
  55 synthetic shapes, each moving a smooth patch of 5-30 % of the vertices (realistic
  sparsity: an AU moves part of a head), plus the worst case where every vertex moves in
  every shape;
* the demo target (Demosthenes, resources/demo) with the same kind of deltas for the full
  export job (glb, OBJ+PLY frames, MP4, curves) of the six emotion clips (30 frames at 24 fps);
* evaluation: 55 shapes on 10k, 50k (nefertiti) and 1M vertices, one frame into a
  preallocated output, with every vertex moving in every shape (worst case) and with only a
  40 % face region moving; all 55 weights non-zero, and the weights of the six emotion clips
  (2-7 AUs, up to 13 shapes active per frame, as when scrubbing a clip).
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


def bench_glb(rows, mesh, shape_names, animations):
    from faceapp.io.export_gltf import build_glb

    for label, dense in (("sparse patches", False), ("every vertex moves", True)):
        deltas = patch_deltas(mesh.vertices, len(shape_names), seed=1, dense=dense)
        with tempfile.TemporaryDirectory() as folder:
            from faceapp.io.export_gltf import write_glb

            path = Path(folder) / "face.glb"
            seconds = time_best(lambda: write_glb(path, mesh, shape_names, deltas, animations), 3)
            size = path.stat().st_size
        build = time_best(lambda: build_glb(mesh, shape_names, deltas, animations), 1)
        rows.append((f"glb export, 50k target, {len(shape_names)} shapes, 6 clips ({label})",
                     f"{seconds:.2f} s", f"{size / 1e6:.1f} MB; build only {build:.2f} s; goal <= 5 s"))


def bench_evaluation(rows, shape_names, clip_tracks, nefertiti):
    rng = np.random.default_rng(2)
    clip_frames = np.concatenate([w for _, w in clip_tracks.values()])
    active = (clip_frames != 0).sum(axis=1)
    all_weights = rng.uniform(0.1, 1.0, len(shape_names))
    for label, n in (("10k", 10_000), ("50k", nefertiti.n_vertices), ("1M", 1_000_000)):
        neutral = nefertiti.vertices if n == nefertiti.n_vertices else rng.normal(size=(n, 3))
        for case, kwargs in (("every vertex moves", dict(dense=True)),
                             ("a face region of 40 % moves", dict(region=0.4))):
            evaluator = BlendshapeEvaluator(neutral, patch_deltas(neutral, len(shape_names), seed=5, **kwargs))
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


def bench_demo(rows, shape_names, quick: bool):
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
        rows.append((f"demo target ({demo.n_vertices} vertices), 6 clips x 30 frames: {name}",
                     f"{result.seconds[name]:.2f} s", ""))
    rows.append((f"demo target: whole export job ({', '.join(formats)})", f"{total:.2f} s", ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the video renders")
    args = parser.parse_args(argv)
    shape_names = load_template().coarse.shape_names
    nefertiti = load_mesh(faceapp.shared_data_dir() / "targets" / "nefertiti" / "nefertiti.obj").mesh
    clips, tracks = clip_weights(shape_names)
    rows: list[tuple[str, str, str]] = []
    bench_glb(rows, nefertiti, shape_names, tracks)
    bench_evaluation(rows, shape_names, tracks, nefertiti)
    bench_demo(rows, shape_names, args.quick)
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
