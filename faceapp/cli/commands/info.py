"""``faceapp info TARGET [--json]`` and ``faceapp info --template [--json]``.

``--template`` describes the shipped template face (counts, neutral mesh files, the 44
landmarks, the AU table, the source shapes). ``TARGET`` describes a mesh or point cloud file
(filled in by the mesh I/O part).
"""

from __future__ import annotations

NAME = "info"
HELP = "describe a target mesh or point cloud, or the template face (--template)"
ORDER = 20


def configure(parser) -> None:
    parser.add_argument("target", nargs="?", metavar="TARGET", help="mesh or point cloud file to describe")
    parser.add_argument("--template", action="store_true", help="describe the template face instead of a file")
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")


def _print_template(summary: dict, as_json: bool) -> None:
    import json

    if as_json:
        print(json.dumps(summary, indent=1))
        return
    print(f"template: {summary['coarse_vertices']} coarse / {summary['dense_vertices']} dense vertices "
          f"({summary['coarse_triangles']} / {summary['dense_triangles']} triangles)")
    for level, path in summary["neutral_meshes"].items():
        print(f"  {level} neutral: {path}")
    print(f"  openings (coarse vertices): " + ", ".join(f"{k} {v}" for k, v in summary["openings"].items()))
    print(f"  {len(summary['landmarks'])} landmarks: " + ", ".join(l["name"] for l in summary["landmarks"]))
    print(f"  {len(summary['shapes'])} source shapes")
    print(f"  {len(summary['aus'])} AU entries:")
    for au in summary["aus"]:
        shapes = " + ".join(f"{w:g}*{s}" if w != 1 else s for s, w in au["shapes"].items())
        arkit = f"  [ARKit {au['arkit']}]" if au["arkit"] else ""
        print(f"    {au['key']:<12} {au['name']:<26} {au['side']:<4} {shapes}{arkit}")


def run(args) -> int:
    import sys

    if args.template:
        if args.target is not None:
            print("faceapp info: give either TARGET or --template, not both", file=sys.stderr)
            return 2
        from faceapp.io.template import template_summary

        _print_template(template_summary(), args.json)
        return 0
    if args.target is None:
        print("faceapp info: give a TARGET file or --template", file=sys.stderr)
        return 2
    print("faceapp info: describing target files is not available yet", file=sys.stderr)
    return 1
