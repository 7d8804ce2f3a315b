"""``faceapp info TARGET [--json]`` and ``faceapp info --template [--json]``.

``--template`` describes the shipped template face (counts, neutral mesh files, the 44
landmarks, the AU table, the source shapes). ``TARGET`` describes a mesh or point cloud file:
kind (triangles/quads/polygons/points), counts, parts, holes, bounding box and size, which
attributes it has, the reader's warnings and the likely up/forward axes
(:func:`faceapp.core.orientation.estimate_orientation`).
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
    print("  openings (coarse vertices): " + ", ".join(f"{k} {v}" for k, v in summary["openings"].items()))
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
    summary = describe_target(args.target)
    if args.json:
        import json

        print(json.dumps(summary, indent=1))
    else:
        _print_target(summary)
    return 0


def describe_target(path) -> dict:
    """What ``faceapp info TARGET --json`` prints: the pipeline's target summary plus
    attributes, size and the likely orientation."""
    import numpy as np

    from faceapp.core.orientation import estimate_orientation
    from faceapp.pipeline.target import load_target, target_summary

    target = load_target(path)
    mesh = target.mesh
    summary = target_summary(target)
    summary["size"] = [float(x) for x in (mesh.bounds[1] - mesh.bounds[0])]
    summary["uvs"] = mesh.face_uvs is not None and bool(np.any(mesh.face_uvs >= 0))
    summary["colors"] = mesh.colors is not None
    summary["normals"] = mesh.vertex_normals is not None or mesh.face_normals is not None
    summary["texture"] = mesh.texture_path
    try:
        orientation = estimate_orientation(mesh.vertices, None if mesh.is_points else mesh.triangles)
        summary["orientation"] = orientation.as_dict()
    except ValueError as error:  # too few points, no surface near a symmetry plane
        summary["orientation"] = None
        summary["warnings"] = list(summary["warnings"]) + [f"orientation not estimated: {error}"]
    return summary


def _vector(values) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in values) + ")"


def _print_target(summary: dict) -> None:
    print(f"{summary['file']}: {str(summary['format']).upper()}, {summary['kind']}")
    if summary["kind"] == "points":
        print(f"  {summary['vertices']} points")
    else:
        print(f"  {summary['vertices']} vertices, {summary['faces']} faces ({summary['triangles']} triangles), "
              f"{summary['parts']} part(s), {summary['holes']} hole(s)"
              + (f" (joined at {summary['repeated_vertices']} repeated vertices: texture seams)"
                 if summary.get("repeated_vertices") else ""))
    if summary.get("turned_triangles"):
        print(f"  {summary['turned_triangles']} triangles wound against the rest of their surface "
              "(faceapp turns them for its own use; the exports keep them as they are)")
    bounds = summary["bounds"]
    size = " x ".join(f"{v:.4g}" for v in summary["size"])
    print(f"  bounding box {_vector(bounds['min'])} .. {_vector(bounds['max'])}, size {size} "
          f"(diagonal {summary['diagonal']:.4g})")
    print("  attributes: " + ", ".join(f"{name} {'yes' if summary[key] else 'no'}"
                                       for name, key in (("UVs", "uvs"), ("colours", "colors"), ("normals", "normals"))))
    if summary.get("texture"):
        print(f"  texture: {summary['texture']}")
    orientation = summary.get("orientation")
    if orientation:
        print(f"  likely up {orientation['up']} (confidence {orientation['up_confidence']:.2f}), "
              f"forward {orientation['forward']} (confidence {orientation['forward_confidence']:.2f})")
    for warning in summary["warnings"]:
        print(f"  warning: {warning}")
