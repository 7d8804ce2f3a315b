"""``faceapp demo [--headless] [--out DIR]``: the whole job on the bundled demo target.

With a display and without ``--headless`` it opens the desktop application on the demo
target; otherwise it runs the headless job (:mod:`faceapp.pipeline.demo`: every export, with
``report.json``) into DIR.
"""

from __future__ import annotations

NAME = "demo"
HELP = "run the whole job on the bundled demo target (GUI when a display exists)"
ORDER = 5


def configure(parser) -> None:
    parser.add_argument("--headless", action="store_true",
                        help="run without the GUI and write the outputs to --out")
    parser.add_argument("--out", metavar="DIR", default="demo-out",
                        help="folder for the headless outputs (default: demo-out)")


def run(args) -> int:
    import sys

    from faceapp.gui.app import display_available
    from faceapp.pipeline.demo import demo_target_path, run_demo

    if not args.headless and display_available():
        from faceapp.gui.app import run_gui

        return run_gui(demo_target_path())
    if not args.headless:
        print("faceapp: no display: running the demo headless", file=sys.stderr)
    demo = run_demo(args.out, progress=lambda text: print(text, file=sys.stderr, flush=True))
    print(demo.report_path)
    return 0
