"""``faceapp run TARGET --landmarks LM.json --out DIR --export shapes[,glb,...]``: the whole job.

Registration (as ``faceapp register``: conformed template, errors and report.json in DIR),
then transfer of every source shape and AU onto the conformed template (``--method``), movement
mapping onto the target and the quality checks, then the exports:

- ``shapes``: ``DIR/shapes/<name>.ply`` for every source shape (``mouthSmile_L.ply`` ...) and
  every AU (``AU12.ply``, ``AU12L.ply`` ...), each the full target in its own vertex order;
- ``glb``, ``frames``, ``video``, ``curves``: the emotion clips (``--emotions``, ``--clips``,
  ``--fps``, ``--frames``, ``--mode``) animated on the target (:mod:`faceapp.pipeline.export`).

``report.json`` gets ``transfer`` (method, shape count), ``quality`` and ``timings_s``
(``transfer``, ``mapping``, ``quality``, ``export``) on top of the registration's sections.
With ``--cut-openings``, fused lips or lids (a scan's closed mouth) are cut open first.
"""

from __future__ import annotations

NAME = "run"
HELP = "register, transfer every shape and AU, map them onto the target and export (shapes, glb, ...)"
ORDER = 50

EXPORTS = ("shapes", "glb", "frames", "video", "curves")
#: faceapp.core.transfer.METHODS and DEFAULT_METHOD, repeated so that ``faceapp --help`` imports
#: no numpy (tests/test_transfer_pipeline.py checks they agree)
METHODS = ("copy", "paper", "localmap", "sumner")
DEFAULT_METHOD = "localmap"


def _export_list(text: str) -> list[str]:
    import argparse

    items = [t.strip().lower() for t in text.split(",") if t.strip()]
    unknown = [t for t in items if t not in EXPORTS]
    if unknown or not items:
        raise argparse.ArgumentTypeError(f"choose among {', '.join(EXPORTS)} (comma separated), got {text!r}")
    return list(dict.fromkeys(items))


def configure(parser) -> None:
    parser.add_argument("target", metavar="TARGET", help="mesh or point cloud file")
    parser.add_argument("--landmarks", "-l", required=True, metavar="LM.json",
                        help="the target's 44 landmarks (faceapp landmark file)")
    parser.add_argument("--out", "-o", required=True, metavar="DIR", help="folder to write the results into")
    parser.add_argument("--export", "-e", type=_export_list, default=["shapes"], metavar="LIST",
                        help=f"what to write, comma separated: {', '.join(EXPORTS)} (default shapes)")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"expression transfer method (default {DEFAULT_METHOD})")
    parser.add_argument("--cut-openings", action="store_true",
                        help="cut fused lips/lids open along the template's lip and lid lines first")
    parser.add_argument("--emotions", metavar="FILE", default=None,
                        help="emotion clips for glb/frames/video/curves (default: the shipped presets)")
    parser.add_argument("--clips", metavar="NAMES", default=None,
                        help="comma-separated clip names to export (default: all)")
    parser.add_argument("--fps", type=float, default=None, help="override the clips' frame rate")
    parser.add_argument("--frames", type=int, default=None, help="override the clips' frame count")
    parser.add_argument("--mode", choices=("indirect", "direct"), default="indirect",
                        help="animation: blend transferred AUs (indirect) or transfer every frame (direct)")
    parser.add_argument("--log", action="store_true", help="print one line per registration iteration")
    parser.add_argument("--json", action="store_true", help="print the report instead of a summary")


def run(args) -> int:
    import json
    import time
    from pathlib import Path

    from faceapp.io.atomic import atomic_write_text
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template
    from faceapp.pipeline.register import REPORT_NAME, run_registration, write_registration
    from faceapp.pipeline.transfer import cut_openings, transfer_to_target, write_shapes

    started = time.perf_counter()
    template = load_template()
    loaded = load_mesh(args.target)
    landmarks = read_landmarks(args.landmarks, known_names=template.landmark_names)
    load_seconds = time.perf_counter() - started

    def log(step):
        residual = "-" if step.residual != step.residual else f"{100 * step.residual:.3f}%"
        print(f"{step.stage:6s} {step.level:6s} iteration {step.iteration:3d}  residual {residual:>8s}", flush=True)

    registration = run_registration(loaded, landmarks, None, template, on_step=log if args.log else None,
                                    load_seconds=load_seconds, landmarks_path=args.landmarks)
    out = Path(args.out)
    write_registration(out, registration, template)
    report = dict(registration.report)
    result = registration.result
    target = loaded.mesh
    cut = None
    if args.cut_openings:
        target, cut = cut_openings(target, result.dense, template, face_size=result.face_size)
    transfer = transfer_to_target(target, result.dense, template, face_size=result.face_size, method=args.method)
    timings = dict(report["timings_s"])
    timings.update({k: float(v) for k, v in transfer.timings_s.items()})
    report["transfer"] = transfer.report()
    if cut is not None:
        report["transfer"]["cut_openings"] = cut
    report["quality"] = transfer.quality
    outputs = dict(report.get("outputs", {}))
    t0 = time.perf_counter()
    if "shapes" in args.export:
        write_shapes(out, target, transfer)
        outputs["shapes"] = "shapes/"
    animation = [f for f in args.export if f != "shapes"]
    if animation:
        outputs.update(_export_animation(args, out, target, template, transfer, animation))
    timings["export"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - started
    report["timings_s"] = timings
    report["outputs"] = outputs
    atomic_write_text(out / REPORT_NAME, json.dumps(report, indent=2) + "\n")
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    reg = report["registration"]
    quality = report["quality"]
    print(f"{out}: registration {reg['status']} (fit p95 {100 * reg['fit_error']['p95']:.2f}% of face size); "
          f"{len(transfer.names)} shapes and AUs by {transfer.method} "
          f"(transfer {timings['transfer']:.2f} s, mapping {timings['mapping']:.2f} s); "
          f"{quality['flipped_triangles']['total']} flipped triangles in "
          f"{quality['flipped_triangles']['shapes_with_flips']} shapes; exported {', '.join(args.export)}")
    for opening, entry in quality["openings"].items():
        if entry.get("fused"):
            print(f"note: the target's {opening.replace('_', ' ')} is closed (fused surface); "
                  "--cut-openings cuts it open so it can open")
    if reg["failure"]:
        print(f"registration failed: {reg['failure']}")
    for warning in reg["warnings"]:
        print(f"warning: {warning}")
    return 0


def _export_animation(args, out, target, template, transfer, formats) -> dict:
    """Animate the emotion clips on the target; returns {format: relative paths}."""
    import numpy as np

    from faceapp.io.emotions import load_emotions, select_clips
    from faceapp.pipeline.export import export_animation

    known = set(transfer.names)
    clips = load_emotions(args.emotions, known_keys=known)
    if args.clips:
        clips = select_clips(clips, [c.strip() for c in args.clips.split(",") if c.strip()])
    source_deltas = frame_transfer = None
    if args.mode == "direct":
        from faceapp.core.transfer import prepare_transfer
        from faceapp.pipeline.transfer import LEVEL, source_deviations

        lvl = template.level(LEVEL)
        _, _, source_deltas = source_deviations(template, LEVEL)
        prepared = prepare_transfer(transfer.method, lvl.neutral, transfer.conformed, lvl.triangles,
                                    lvl.rim)

        def frame_transfer(source_frame):
            return transfer.movement.apply(prepared.apply(source_frame))

    result = export_animation(target, transfer.names, transfer.target_deltas, clips, out, formats=formats,
                              fps=args.fps, frames=args.frames, mode=args.mode,
                              source_deltas=None if source_deltas is None else np.asarray(source_deltas, np.float32),
                              frame_transfer=frame_transfer)
    return {fmt: [str(p.relative_to(out)) for p in paths] for fmt, paths in result.files.items()}
