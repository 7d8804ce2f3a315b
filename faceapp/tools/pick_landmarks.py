"""Place landmarks by reading pixel positions off a rendered view of the target.

    python -m faceapp.tools.pick_landmarks TARGET --out LM.json [--view front] [--center NAMES|x,y,z]
        [--zoom 0.5] [--image view.png] [name=px,py ...] [name=@vertex ...]

1. Render a view: the picture (``--image``, default ``<out>.view.png``) has a pixel grid
   (labelled lines every 50 px, ticks every 10 px) and the landmarks already in ``LM.json``
   drawn on it; the exact camera is saved beside it (``view.camera.json``).
2. Read the pixel positions of the points you want off the picture and run again with
   ``--camera view.camera.json name=px,py ...``: each pick is back-projected through that
   camera onto the surface (first ray hit on a mesh; on a point cloud the front-most point
   nearest the ray) and written into ``LM.json`` (atomically; other landmarks and the file's
   extras are kept). ``name=@123`` puts a landmark exactly on vertex 123.

Views (``--view``): ``front``, ``left``/``right`` (three-quarter, 40 degrees), ``profile_left``/
``profile_right``, ``below``/``above`` (30 degrees), relative to the face's own frame (from the
landmarks already placed: at least 3), or ``OUT[/UP]`` in world terms (``+z``, ``-y/+z``,
``0,0.3,-1/0,1,0``; see :mod:`faceapp.tools.landmark_sheet`; write ``--view=-z`` when it starts with
a minus). ``--turn`` / ``--tilt`` add
degrees towards the subject's left / from above. ``--center`` is a point ``x,y,z`` or the
middle of named landmarks (``eye_outer_L,eye_inner_L``); ``--zoom`` the image width as a
fraction of the face size (default 1.6: the whole face).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from faceapp.core.landmarks import LandmarkSet
from faceapp.core.mesh import Mesh
from faceapp.tools.landmark_sheet import (FaceFrame, caption, draw_depth_steps, draw_edges, draw_landmarks, relief_image, face_frame, font,
                                          load_target_mesh, parse_vector, save_png, template_landmarks,
                                          view_for)

NAMED_VIEWS = {"front": (0.0, 0.0), "left": (40.0, 0.0), "right": (-40.0, 0.0), "profile_left": (90.0, 0.0),
               "profile_right": (-90.0, 0.0), "below": (0.0, -30.0), "above": (0.0, 30.0)}


# ---------------------------------------------------------------------------- cameras
def view_to_dict(view) -> dict:
    return {"center": [float(x) for x in view.center], "forward": [float(x) for x in view.forward],
            "up": [float(x) for x in view.up], "pixel_size": float(view.pixel_size), "size": int(view.width),
            "distance": float(view.distance)}


def view_from_dict(data: dict):
    from faceapp.core.landmark_detection import OrthoView

    return OrthoView.looking(data["center"], data["forward"], data["up"], data["pixel_size"], data["size"],
                             data["distance"])


def turned_out(frame: FaceFrame, turn: float, tilt: float) -> np.ndarray:
    """The frame's out direction turned ``turn`` degrees towards the subject's left, then
    ``tilt`` degrees towards the face's up (a camera above the face)."""
    out = frame.turned(turn)
    t = np.radians(tilt)
    return np.cos(t) * out + np.sin(t) * frame.up


def make_view(mesh: Mesh, landmarks: LandmarkSet, view: str, center: str | None, zoom: float, size: int,
              turn: float = 0.0, tilt: float = 0.0):
    """The :class:`OrthoView` described by the command-line options."""
    named = view in NAMED_VIEWS
    frame = face_frame(landmarks if len(landmarks) else None, mesh.vertices, None if named else view)
    base_turn, base_tilt = NAMED_VIEWS.get(view, (0.0, 0.0))
    out = turned_out(frame, base_turn + turn, base_tilt + tilt)
    up = frame.up - out * float(frame.up @ out)
    if center:
        names = [c.strip() for c in center.split(",")]
        if all(n in landmarks for n in names):
            point = landmarks.as_array(names).mean(axis=0)
        else:
            point = parse_vector_point(center)
    else:
        point = frame.center
    return view_for(mesh.vertices, point, out, up, zoom * frame.size, size)


def parse_vector_point(text: str) -> np.ndarray:
    try:
        point = np.array([float(v) for v in text.split(",")], dtype=np.float64)
    except ValueError:
        raise ValueError(f"--center {text!r}: expected x,y,z or names of placed landmarks") from None
    if point.shape != (3,):
        raise ValueError(f"--center {text!r}: expected x,y,z or names of placed landmarks")
    return point


# ---------------------------------------------------------------------------- back-projection
def ray_hits(mesh: Mesh, view, pixels) -> np.ndarray:
    """(m, 3) float: where the camera rays through image positions ``pixels`` (m, 2) first meet
    the target (NaN rows: the ray misses). A mesh is ray cast (trimesh); on a point cloud the
    hit is the point nearest the ray among the front-most ones within two point spacings."""
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    origins = view.unproject(pixels, np.zeros(len(pixels)))
    direction = np.asarray(view.forward, dtype=np.float64)
    out = np.full((len(pixels), 3), np.nan)
    if mesh.is_points:
        from faceapp.io.render_views import point_spacing

        points = mesh.vertices
        reach = max(2.0 * point_spacing(points), 2.0 * view.pixel_size)
        for k, origin in enumerate(origins):
            rel = points - origin
            along = rel @ direction
            across = np.linalg.norm(rel - np.outer(along, direction), axis=1)
            near = np.flatnonzero((across <= reach) & (along > 0))
            if len(near) == 0:
                continue
            front = along[near].min()
            layer = near[along[near] <= front + reach]
            out[k] = points[layer[np.argmin(across[layer])]]
        return out
    import trimesh

    surface = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
    locations, ray_index, _ = surface.ray.intersects_location(origins, np.tile(direction, (len(pixels), 1)),
                                                              multiple_hits=True)
    for k in range(len(pixels)):
        mine = locations[ray_index == k]
        if len(mine):
            out[k] = mine[np.argmin((mine - origins[k]) @ direction)]
    return out


def parse_pick(text: str) -> tuple[str, str, object]:
    """``name=px,py`` -> (name, "pixel", (px, py)); ``name=@123`` -> (name, "vertex", 123)."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise ValueError(f"{text!r}: expected name=px,py or name=@vertex")
    if value.startswith("@"):
        try:
            return name, "vertex", int(value[1:])
        except ValueError:
            raise ValueError(f"{text!r}: expected name=@vertex-index") from None
    try:
        px, py = (float(v) for v in value.split(","))
    except ValueError:
        raise ValueError(f"{text!r}: expected name=px,py (two numbers)") from None
    return name, "pixel", (px, py)


def apply_picks(mesh: Mesh, view, landmarks: LandmarkSet, picks, known_names=None) -> tuple[LandmarkSet, list[str]]:
    """``landmarks`` with every pick placed on the surface; returns (new set, report lines)."""
    parsed = [parse_pick(p) for p in picks]
    if known_names is not None:
        unknown = [name for name, _, _ in parsed if name not in known_names]
        if unknown:
            raise ValueError(f"unknown landmark name(s): {', '.join(unknown)}")
    pixel_picks = [(name, value) for name, kind, value in parsed if kind == "pixel"]
    hits = ray_hits(mesh, view, [v for _, v in pixel_picks]) if pixel_picks else np.zeros((0, 3))
    hit_of = {name: hits[k] for k, (name, _) in enumerate(pixel_picks)}
    report = []
    for name, kind, value in parsed:
        if kind == "vertex":
            if not 0 <= value < mesh.n_vertices:
                raise ValueError(f"{name}=@{value}: the target has {mesh.n_vertices} vertices")
            position = mesh.vertices[value]
        else:
            position = hit_of[name]
            if not np.isfinite(position).all():
                raise ValueError(f"{name}={value[0]:g},{value[1]:g}: the ray through that pixel misses the target")
        old = landmarks.position(name) if name in landmarks else None
        landmarks = landmarks.with_position(name, position, confidence=1.0, source="user")
        moved = "" if old is None else f" (moved {np.linalg.norm(position - old):.4g})"
        report.append(f"{name}: {', '.join(f'{x:.6g}' for x in position)}{moved}")
    return landmarks, report


# ---------------------------------------------------------------------------- the picture
def draw_grid(image, step: int = 50, tick: int = 10):
    """Pixel grid on a PIL image: faint lines every ``step`` px labelled on the edges, ticks every ``tick``."""
    from PIL import Image, ImageDraw

    overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    w, h = image.size
    for x in range(0, w, tick):
        length = 12 if x % step == 0 else 5
        draw.line([(x, 0), (x, length)], fill=(255, 255, 0, 255))
        draw.line([(x, h - length), (x, h)], fill=(255, 255, 0, 255))
    for y in range(0, h, tick):
        length = 12 if y % step == 0 else 5
        draw.line([(0, y), (length, y)], fill=(255, 255, 0, 255))
        draw.line([(w - length, y), (w, y)], fill=(255, 255, 0, 255))
    for x in range(step, w, step):
        draw.line([(x, 0), (x, h)], fill=(255, 255, 0, 70 if x % (2 * step) else 110))
    for y in range(step, h, step):
        draw.line([(0, y), (w, y)], fill=(255, 255, 0, 70 if y % (2 * step) else 110))
    image.paste(Image.alpha_composite(image.convert("RGBA"), overlay).convert("RGB"))
    draw = ImageDraw.Draw(image)
    small = font(11)
    for x in range(step, w, step):
        for y_text in (14, h - 26):
            draw.text((x + 2, y_text), str(x), font=small, fill=(255, 255, 0), stroke_width=2, stroke_fill=(0, 0, 0))
    for y in range(step, h, step):
        for x_text in (14, w - 40):
            draw.text((x_text, y - 6), str(y), font=small, fill=(255, 255, 0), stroke_width=2, stroke_fill=(0, 0, 0))


def render_pick_view(mesh: Mesh, view, landmarks: LandmarkSet, title: str = "", labels: str = "index",
                     edges: bool = False, vertex_ids: bool = False, steps: float = 0.0, shading: str = "plain",
                     light=None):
    """The rendering of ``view`` with the grid and the placed landmarks, as a PIL image
    (optionally the mesh edges and vertex indices too; depth steps over ``steps`` world units in cyan)."""
    from PIL import Image

    from faceapp.io.render_views import ViewRenderer

    with ViewRenderer(mesh, size=view.width) as renderer:
        image, depth = renderer.render(view)
    if shading == "relief":
        # smooth over about one triangle so that facets do not show as relief
        e = mesh.edges
        spacing = float(np.median(np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1))) if len(e) else 0.0
        image = relief_image(depth, view.pixel_size, smooth=float(np.clip(0.35 * spacing / view.pixel_size, 1.5, 15.0)),
                             **({} if light is None else {"light": light}))
    picture = Image.fromarray(image)
    if edges or vertex_ids:
        draw_edges(picture, view, depth, mesh.vertices, mesh.edges, 3 * view.pixel_size, vertex_ids=vertex_ids)
    if steps > 0:
        draw_depth_steps(picture, depth, steps + 2 * view.pixel_size)
    draw_grid(picture)
    if len(landmarks):
        names, _ = template_landmarks()
        index_of = {n: (names.index(n) if n in names else i) for i, n in enumerate(landmarks.names)}
        size = float(np.linalg.norm(np.ptp(landmarks.positions, axis=0))) if len(landmarks) > 1 else 0.0
        tolerance = max(0.02 * size, 3 * view.pixel_size)
        draw_landmarks(picture, view, depth, landmarks.names, landmarks.positions, tolerance, radius=4.0,
                       labels=labels, label_size=12, index_of=index_of)
    if title:
        caption(picture, title, size=13)
    return picture


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m faceapp.tools.pick_landmarks", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("target", help="mesh / point-cloud file, or a shared target folder name")
    parser.add_argument("picks", nargs="*", help="name=px,py (pixel in the camera's picture) or name=@vertex")
    parser.add_argument("--out", required=True, help="landmark file to update (created if missing)")
    parser.add_argument("--start", help="landmark file to start from when --out does not exist yet")
    parser.add_argument("--camera", help="reuse the exact camera saved with an earlier picture (*.camera.json)")
    parser.add_argument("--view", default="front", help="front, left, right, profile_left, profile_right, below, "
                                                         "above, or OUT[/UP] (default front)")
    parser.add_argument("--turn", type=float, default=0.0, help="extra degrees towards the subject's left")
    parser.add_argument("--tilt", type=float, default=0.0, help="extra degrees from above")
    parser.add_argument("--center", help="x,y,z or landmark names (their middle) at the image centre")
    parser.add_argument("--zoom", type=float, default=1.6, help="image width as a fraction of the face size")
    parser.add_argument("--size", type=int, default=700, help="image size in pixels (default 700)")
    parser.add_argument("--image", help="picture to write (default: <out>.view.png)")
    parser.add_argument("--labels", choices=("index", "name", "none"), default="index")
    parser.add_argument("--edges", action="store_true", help="draw the mesh edges")
    parser.add_argument("--vertex-ids", action="store_true", help="draw the mesh edges and vertex indices")
    parser.add_argument("--steps", type=float, default=0.01,
                        help="mark depth steps larger than this fraction of the face size in cyan (0: off; default 0.01)")
    parser.add_argument("--shading", choices=("plain", "relief"), default="plain",
                        help="relief: raking light and curvature from the depth buffer (shows lip borders, lid margins)")
    parser.add_argument("--light", help="relief light direction in camera terms x,y,z (x right, y up, z to the viewer)")
    parser.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                        help="set a top-level extra of the landmark file (e.g. placed_by=hand-checked)")
    args = parser.parse_intermixed_args(argv)

    from faceapp.errors import FaceappError
    from faceapp.io.atomic import atomic_write_text
    from faceapp.io.landmarks import read_landmarks, write_landmarks

    names, _ = template_landmarks()
    out = Path(args.out)
    try:
        path, mesh = load_target_mesh(args.target)
        if out.exists():
            landmarks = read_landmarks(out, known_names=names)
        elif args.start:
            landmarks = read_landmarks(args.start, known_names=names)
        else:
            landmarks = LandmarkSet()
        if args.camera:
            view = view_from_dict(json.loads(Path(args.camera).read_text(encoding="utf-8")))
        else:
            view = make_view(mesh, landmarks, args.view, args.center, args.zoom, args.size, args.turn, args.tilt)
        changed = bool(args.picks or args.meta)
        if args.picks:
            landmarks, report = apply_picks(mesh, view, landmarks, args.picks, known_names=names)
            print("\n".join(report))
        for item in args.meta:
            key, sep, value = item.partition("=")
            if not sep or not key or key in ("format", "version", "landmarks"):
                raise ValueError(f"--meta {item!r}: expected KEY=VALUE")
            landmarks = LandmarkSet(landmarks.names, landmarks.positions, landmarks.confidence, landmarks.sources,
                                    extras={**landmarks.extras, key: value})
        if changed or not out.exists():
            if len(landmarks):
                order = sorted(range(len(landmarks)), key=lambda i: names.index(landmarks.names[i]))
                landmarks = LandmarkSet(tuple(landmarks.names[i] for i in order), landmarks.positions[order],
                                        None if landmarks.confidence is None else landmarks.confidence[order],
                                        None if landmarks.sources is None else tuple(landmarks.sources[i] for i in order),
                                        extras=landmarks.extras)
                write_landmarks(out, landmarks)
                print(f"wrote {out} ({len(landmarks)} landmarks)")
        image_path = Path(args.image) if args.image else out.with_suffix(".view.png")
        missing = [n for n in names if n not in landmarks]
        title = f"{path.name}: {len(landmarks)} placed" + (f", {len(missing)} missing" if missing else "")
        step = 0.0
        if args.steps > 0:
            step = args.steps * face_frame(landmarks if len(landmarks) >= 3 else None, mesh.vertices,
                                           None if len(landmarks) >= 3 else "+z").size
        picture = render_pick_view(mesh, view, landmarks, title, labels=args.labels, edges=args.edges,
                                   vertex_ids=args.vertex_ids, steps=step,
                                   shading=args.shading, light=None if args.light is None else parse_vector(args.light))
        save_png(picture, image_path, colors=224)
        camera_path = image_path.with_suffix(".camera.json")
        atomic_write_text(camera_path, json.dumps(view_to_dict(view), indent=1) + "\n")
        print(f"picture {image_path}, camera {camera_path}")
    except (FaceappError, ValueError, KeyError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
