"""``faceapp landmarks TARGET --out LM.json``: propose all 44 landmarks automatically.

Renders the target off-screen from candidate views, runs MediaPipe's face detector and Face
Mesh model, keeps the most frontal confident view and back-projects the points onto the
surface; then fits the template to them (unsure ones hardly pull) and reads the landmarks off
the fit (:mod:`faceapp.pipeline.propose`). When no view shows a confident face (stylised or
non-human faces, partial point clouds) the template is fitted from the target's geometry alone
(symmetry plane, nose, width). Every landmark gets a ``confidence`` in [0, 1] (below 0.5: check
it) and a ``source`` ("detector+fit", "fit", "geometry" for the nose tip moved to the nose's
most protruding part, or "detector" with ``--detector-only``) in the
standard landmark file. Works on any mesh or point cloud faceapp reads, in any units and
orientation.
"""

from __future__ import annotations

NAME = "landmarks"
HELP = "propose the 44 landmarks of a target automatically (face detector on rendered views + template fit)"
ORDER = 30


def configure(parser) -> None:
    parser.add_argument("target", metavar="TARGET", help="mesh or point cloud file")
    parser.add_argument("--out", "-o", required=True, metavar="LM.json", help="landmark file to write")
    parser.add_argument("--size", type=int, default=320, metavar="PX",
                        help="rendering size in pixels (default 320)")
    path = parser.add_mutually_exclusive_group()
    path.add_argument("--detector-only", action="store_true",
                      help="keep the detector's landmarks (no template fit; fails when no face is found)")
    path.add_argument("--no-detector", action="store_true",
                      help="skip the detector: fit the template from the target's geometry alone")
    parser.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    parser.add_argument("--verbose", "-v", action="store_true", help="also print the view search log")


def run(args) -> int:
    import json
    import sys

    from faceapp.io.landmarks import write_landmarks
    from faceapp.pipeline.propose import propose_landmarks
    from faceapp.pipeline.target import load_target

    if not 128 <= args.size <= 2048:
        print("faceapp landmarks: --size must be between 128 and 2048", file=sys.stderr)
        return 2
    target = load_target(args.target)
    if args.detector_only:
        options = {"check": False, "fallback": None}
    elif args.no_detector:
        options = {"detector": False}
    else:
        options = {}
    proposal = propose_landmarks(target.mesh, size=args.size, **options)
    path = write_landmarks(args.out, proposal.landmark_set())
    flagged = proposal.flagged
    if args.json:
        print(json.dumps({"out": str(path), "landmarks": len(proposal.names), "sources": list(proposal.sources),
                          **proposal.extras()}, indent=1))
        return 0
    counts = {s: proposal.sources.count(s) for s in dict.fromkeys(proposal.sources)}
    paths = ", ".join(f"{n} {s}" for s, n in counts.items())
    detail = ("the detected face fitted badly: the geometric fit's landmarks" if proposal.detection_rejected
              else "no face detected") if proposal.detection is None else (
        f"{proposal.detection.views} views, face score {proposal.detection.estimate.observation.score:.2f}")
    print(f"{path}: {len(proposal.names)} landmarks ({paths}) in {proposal.seconds:.1f} s ({detail})")
    if flagged:
        print(f"check {len(flagged)} with confidence < 0.5: {', '.join(flagged)}")
    if args.verbose:
        for line in proposal.report:
            print(line)
    return 0
