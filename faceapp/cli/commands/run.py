"""``faceapp run TARGET --landmarks LM.json|auto --out DIR --export shapes,glb,...``: the whole job.

Argument parsing over one :func:`faceapp.pipeline.job.run_job` call (see that module for the
stages and the layout of DIR). Registration (``DIR/registration/``), transfer of every source
shape and AU (``--method``), movement mapping onto the target and the quality checks, then the
exports:

- ``shapes``: ``DIR/shapes/<name>.ply`` for every source shape (``mouthSmile_L.ply`` ...) and
  every AU (``AU12.ply``, ``AU12L.ply`` ...), each the full target in its own vertex order;
- ``glb``, ``frames``, ``video``, ``curves``: the emotion clips (``--emotions``, ``--fps``,
  ``--frames``, ``--mode``) animated on the target.

``DIR/report.json`` (format ``faceapp-job-report``) holds the settings, every stage's time, the
registration, ``transfer`` (method, shape count, expression scale), ``quality``, ``export``,
``timings_s`` and ``outputs``. Nothing is written unless the whole job succeeds.
"""

from __future__ import annotations

NAME = "run"
HELP = "register, transfer every shape and AU, map them onto the target and export (shapes, glb, ...)"
ORDER = 50

from faceapp.core.transfer_settings import DEFAULT_METHOD, METHODS  # noqa: E402 (no numpy in it)

#: faceapp.pipeline.job.EXPORTS and the expression scales, repeated so that ``faceapp --help``
#: imports no numpy (tests check they agree)
EXPORTS = ("shapes", "glb", "frames", "video", "curves")
EXPRESSION_SCALES = ("face", "absolute")


def _export_list(text: str) -> list[str]:
    import argparse

    items = [t.strip().lower() for t in text.split(",") if t.strip()]
    if items == ["all"]:
        return list(EXPORTS)
    unknown = [t for t in items if t not in EXPORTS]
    if unknown or not items:
        raise argparse.ArgumentTypeError(f"choose among {', '.join(EXPORTS)} or all (comma separated), got {text!r}")
    return list(dict.fromkeys(items))


def _positive_int(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a whole number is needed, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"at least 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number is needed, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"a positive number is needed, got {text!r}")
    return value


def configure(parser) -> None:
    parser.add_argument("target", metavar="TARGET", help="mesh or point cloud file")
    parser.add_argument("--landmarks", "-l", required=True, metavar="LM.json|auto",
                        help="the target's 44 landmarks (faceapp landmark file), or auto to propose them")
    parser.add_argument("--out", "-o", required=True, metavar="DIR", help="folder to write the results into")
    parser.add_argument("--export", "-e", type=_export_list, default=["shapes"], metavar="LIST",
                        help=f"what to write, comma separated: {', '.join(EXPORTS)} or all (default shapes)")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"expression transfer method (default {DEFAULT_METHOD})")
    parser.add_argument("--cut-openings", action="store_true",
                        help="cut fused lips/lids open along the template's lip and lid lines first")
    parser.add_argument("--no-unfold", action="store_true",
                        help="keep the shapes as transferred: do not open the triangles they turn over beyond "
                             "the source shapes' own")
    parser.add_argument("--expression-scale", choices=EXPRESSION_SCALES, default="face",
                        help="face (default): expressions scale with the face's size, the only right choice "
                             "when the units are unknown; absolute: the source's physical size (needs --units)")
    parser.add_argument("--units", metavar="UNIT", default=None,
                        help="the target's length unit: mm, cm, m, in, or the length of one unit in metres")
    parser.add_argument("--emotions", metavar="NAMES", default="all",
                        help="comma-separated emotion clips for glb/frames/video/curves, or all (default)")
    parser.add_argument("--emotions-file", metavar="FILE", default=None,
                        help="an emotion set file (default: the shipped presets)")
    parser.add_argument("--fps", type=_positive_float, default=None, help="override the clips' frame rate")
    parser.add_argument("--frames", type=_positive_int, default=None, help="override the clips' frame count")
    parser.add_argument("--mode", choices=("indirect", "direct"), default="indirect",
                        help="animation: blend transferred AUs (indirect) or transfer every frame (direct)")
    parser.add_argument("--neutral-rest", action="store_true",
                        help="always fit from the neutral template (default: a face with parted lips, a smile or "
                             "half-closed eyes is fitted from the template posed like it)")
    parser.add_argument("--log", action="store_true", help="print one line per registration iteration")
    parser.add_argument("--json", action="store_true", help="print the report instead of a summary")


def run(args) -> int:
    import json
    import sys

    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.pipeline.job import JobSettings, run_job

    settings = JobSettings(target=args.target, out_dir=args.out, landmarks=args.landmarks, method=args.method,
                           cut_openings=args.cut_openings, unfold=not args.no_unfold,
                           expression_scale=args.expression_scale, units=args.units, emotions=args.emotions,
                           emotions_file=args.emotions_file, exports=tuple(args.export), fps=args.fps,
                           frames=args.frames, mode=args.mode,
                           registration_options=(RegistrationOptions(expression_rest=False) if args.neutral_rest
                                                 else None))
    last = {"stage": None}

    def progress(event):
        if event.step is not None:
            if args.log:
                step = event.step
                residual = "-" if step.residual != step.residual else f"{100 * step.residual:.3f}%"
                print(f"{step.stage:6s} {step.level:6s} iteration {step.iteration:3d}  residual {residual:>8s}",
                      flush=True)
            return
        if event.stage != last["stage"] and not args.json:
            last["stage"] = event.stage
            print(f"faceapp run: {event.stage}", file=sys.stderr, flush=True)

    result = run_job(settings, progress=progress)
    report = result.report
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(summary_lines(report, str(result.out_dir)))
    return 0


def summary_lines(report: dict, out: str) -> str:
    """The few lines ``faceapp run`` (and the demo) print about a finished job's report."""
    reg = report.get("registration", {})
    transfer = report.get("transfer", {})
    quality = report.get("quality", {})
    timings = report.get("timings_s", {})
    flips = quality.get("flipped_triangles", {})
    from faceapp.pipeline.transfer import folds_totals

    found, left = folds_totals(quality)
    unfolded = f"opened {found - left} of {found} folds the transfer added, " if "folds_removed" in quality else ""
    lines = [f"{out}: registration {reg.get('status')} (fit p95 {100 * reg.get('fit_error', {}).get('p95', 0):.2f}% "
             f"of face size); {transfer.get('shape_count')} shapes and AUs by {transfer.get('method')} "
             f"(transfer {timings.get('transfer', 0):.2f} s, unfold {timings.get('unfold', 0):.2f} s, "
             f"mapping {timings.get('mapping', 0):.2f} s); {unfolded}"
             f"{flips.get('total', 0)} flipped triangles in {flips.get('shapes_with_flips', 0)} shapes; "
             f"exported {', '.join(report.get('settings', {}).get('exports', []))} "
             f"in {timings.get('total', 0):.1f} s"]
    from faceapp.pipeline.register import rest_expression_text

    expression = rest_expression_text(reg)
    if expression:
        lines.append(expression)
    cut = transfer.get("cut_openings") or {}
    for opening, entry in quality.get("openings", {}).items():
        if entry.get("fused") and not cut.get(opening, {}).get("cut_vertices"):
            lines.append(f"note: the target's {opening.replace('_', ' ')} is closed (fused surface); "
                         "--cut-openings cuts it open so it can open")
    if reg.get("failure"):
        lines.append(f"registration failed: {reg['failure']}")
    for warning in reg.get("warnings", []):
        lines.append(f"warning: {warning}")
    return "\n".join(lines)
