"""``faceapp register TARGET --landmarks LM.json --out DIR``: fit the template to a face.

Rigid stage (landmark similarity, scaled ICP, global affine), then coarse-to-fine non-rigid
fitting (:mod:`faceapp.pipeline.register`). Writes into DIR: ``conformed.ply`` (the dense
template conformed to the target, template vertex order), ``conformed_coarse.ply``,
``template_neutral.ply`` (the template's own neutral, same vertex order), ``fit_error.npy``
(per conformed vertex: distance to the target, target units) and ``report.json`` (target,
landmarks, registration: iterations, fit error as fractions of face size, flipped triangles,
the target's own expression the fit started from (``rest_expression``), status, warnings;
timings). ``--landmarks auto`` proposes the landmarks first
(:func:`faceapp.pipeline.propose.resolve_landmarks`); the report's ``landmarks`` then records
the method, each landmark's source ("detector+fit", "fit", "geometry") and confidence, and the flagged
ones. Exit code 0 also for a fit flagged ``"status": "failed"`` (the report and the printed
summary say why); 1 for input it refuses (with the reason).
"""

from __future__ import annotations

NAME = "register"
HELP = "fit the template to a target face (rigid + coarse-to-fine non-rigid); writes PLYs and report.json"
ORDER = 40


def configure(parser) -> None:
    parser.add_argument("target", metavar="TARGET", help="mesh or point cloud file")
    parser.add_argument("--landmarks", "-l", required=True, metavar="LM.json|auto",
                        help="the target's 44 landmarks (faceapp landmark file), or 'auto' to propose them "
                             "(face detector + template fit, see 'faceapp landmarks')")
    parser.add_argument("--out", "-o", required=True, metavar="DIR", help="folder to write the results into")
    parser.add_argument("--log", action="store_true", help="print one line per iteration")
    parser.add_argument("--smoothness", choices=("bending", "membrane", "edge_length"), default=None,
                        help="smoothness term (default: bending)")
    parser.add_argument("--coarse-only", action="store_true", help="skip the dense level")
    parser.add_argument("--neutral-rest", action="store_true",
                        help="always fit from the neutral template (default: a face with parted lips, a smile or "
                             "half-closed eyes is fitted from the template posed like it)")
    parser.add_argument("--json", action="store_true", help="print the report instead of a summary")


def run(args) -> int:
    import json
    import time
    from dataclasses import replace

    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template
    from faceapp.pipeline.propose import landmark_report, proposal_surface, resolve_landmarks
    from faceapp.pipeline.register import rest_expression_text, run_registration, write_registration

    started = time.perf_counter()
    template = load_template()
    loaded = load_mesh(args.target)
    load_seconds = time.perf_counter() - started
    propose_started = time.perf_counter()
    surface = proposal_surface(loaded, args.landmarks)        # the proposal's index serves the fit too
    landmarks = resolve_landmarks(loaded, args.landmarks, template=template, surface=surface)
    landmark_seconds = time.perf_counter() - propose_started
    options = RegistrationOptions()
    if args.smoothness:
        options = replace(options, smoothness=args.smoothness)
    if args.coarse_only:
        options = replace(options, dense=False)
    if args.neutral_rest:
        options = replace(options, expression_rest=False)

    def log(step):
        residual = "-" if step.residual != step.residual else f"{100 * step.residual:.3f}%"
        print(f"{step.stage:6s} {step.level:6s} iteration {step.iteration:3d}  residual {residual:>8s}  "
              f"matched {100 * step.matched:5.1f}%", flush=True)

    registration = run_registration(loaded, landmarks, options, template, on_step=log if args.log else None,
                                    load_seconds=load_seconds, landmarks_path=args.landmarks, surface=surface)
    registration.report["landmarks"].update(landmark_report(landmarks))
    registration.report["timings_s"]["landmarks"] = landmark_seconds
    registration.report["timings_s"]["total"] += landmark_seconds
    write_registration(args.out, registration, template)
    report = registration.report
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    reg = report["registration"]
    fit = reg["fit_error"]
    t = report["timings_s"]
    print(f"{args.out}: {reg['status']}: fit error mean {100 * fit['mean']:.3f}% p95 {100 * fit['p95']:.3f}% "
          f"max {100 * fit['max']:.2f}% of face size, {reg['flipped_triangles']} flipped triangles, "
          f"{t['total']:.2f} s (rigid {t['rigid']:.2f}, coarse {t['nonrigid_coarse']:.2f}, "
          f"dense {t['nonrigid_dense']:.2f})")
    if reg.get("matched_openings"):
        print(f"openings matched onto the target's holes: {', '.join(reg['matched_openings'])}")
    expression = rest_expression_text(reg)
    if expression:
        print(expression)
    if reg.get("parts_left_out"):
        left_out = reg["parts_left_out"]
        print(f"fitted again to the skin alone: {left_out['parts']} separate parts (eyeballs, teeth, lashes...; "
              f"{left_out['vertices']} vertices) left out, first fit {t['first_pass']:.2f} s")
    flagged = report["landmarks"]["flagged"]
    if report["landmarks"]["method"] != "file":
        counts = ", ".join(f"{n} {s}" for s, n in report["landmarks"].get("source_counts", {}).items())
        print(f"landmarks proposed ({counts}) in {landmark_seconds:.1f} s"
              + (f"; {len(flagged)} to check: {', '.join(flagged)}" if flagged else ""))
    if reg["failure"]:
        print(f"failed: {reg['failure']}")
    for warning in reg["warnings"]:
        print(f"warning: {warning}")
    return 0
