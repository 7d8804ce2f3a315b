"""A check sheet of a target's landmarks: several views with every landmark drawn on them.

    python -m faceapp.tools.landmark_sheet TARGET LM.json --out sheet.png [--view OUT[/UP]]

TARGET is a mesh or point-cloud file (or the name of a folder of the shared targets, e.g.
``nefertiti``); LM.json a faceapp landmark file in the target's coordinates. The sheet shows
the face from the front, from three-quarters right and left and in right profile, and close-ups
of each eye with its brow, the nose and the mouth with the chin; each landmark is a small
shaded disc in its region's colour with its index (a ring where the surface hides it), and a
legend lists index and name. The frontal direction is the face's own, from a similarity fit of
the template's landmarks to the file's (so the target's units and orientation do not matter),
or given with ``--view`` (``+z``, ``-y/+z``, ``0,0.3,-1/0,1,0``: the direction out of the face,
then optionally the face's up).

Rendering goes through :class:`faceapp.io.render_views.ViewRenderer` (the detector's off-screen
renderer); the markers, labels and layout are drawn with Pillow. The helpers here
(:func:`face_frame`, :func:`view_for`, :func:`draw_landmarks`...) are shared with
:mod:`faceapp.tools.pick_landmarks`.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from faceapp.core.landmarks import LandmarkSet
from faceapp.core.mesh import Mesh

#: marker colours (RGB) by landmark region
REGION_COLORS = {
    "brows": (255, 210, 0),
    "nose_bridge": (0, 230, 255),
    "nose_base": (70, 110, 255),
    "eyes": (40, 235, 70),
    "lips": (255, 40, 120),
    "chin": (255, 120, 0),
}
AXES = {"+x": (1.0, 0, 0), "-x": (-1.0, 0, 0), "+y": (0, 1.0, 0), "-y": (0, -1.0, 0),
        "+z": (0, 0, 1.0), "-z": (0, 0, -1.0)}
LOW_POLY = 3000  # close-ups of targets with at most this many vertices show the mesh edges
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf", ".vtk", ".vtp")


def landmark_region(name: str) -> str:
    """The region of a template landmark name ("brows", "nose_bridge", "nose_base", "eyes", "lips", "chin")."""
    if name.startswith("brow_"):
        return "brows"
    if name.startswith("nose_bridge") or name == "nose_tip":
        return "nose_bridge"
    if name.startswith(("nose_", "nostril_")):
        return "nose_base"
    if name.startswith("eye_"):
        return "eyes"
    if name.startswith(("lip_", "mouth_")):
        return "lips"
    return "chin"


# ---------------------------------------------------------------------------- inputs
def resolve_target(target: str) -> Path:
    """A mesh path from a path, a folder holding one mesh, or the name of a shared target
    folder (``nefertiti``)."""
    import faceapp

    path = Path(target)
    if path.exists() and not path.is_dir():
        return path
    for folder in (path, faceapp.shared_data_dir() / "targets" / target):
        if folder.is_dir():
            files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
            if len(files) == 1:
                return files[0]
    raise SystemExit(f"{target}: no such file, folder with one mesh, or shared target")


def load_target_mesh(target: str) -> tuple[Path, Mesh]:
    from faceapp.io.meshes import load_mesh

    path = resolve_target(target)
    return path, load_mesh(path).mesh


def template_landmarks() -> tuple[tuple[str, ...], np.ndarray]:
    """The template's 44 landmark names and (44, 3) positions on its dense neutral (ICT cm, +Y up, +Z out)."""
    from faceapp.io.template import load_template

    template = load_template()
    return template.landmark_names, template.dense.landmark_positions()


def parse_vector(text: str) -> np.ndarray:
    """(3,) float from ``+x``/``-z``... or ``x,y,z``."""
    key = text.strip().lower()
    if key in AXES:
        return np.array(AXES[key], dtype=np.float64)
    try:
        vector = np.array([float(v) for v in key.split(",")], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{text!r}: expected +x, -y, ... or three numbers x,y,z") from None
    if vector.shape != (3,) or not np.isfinite(vector).all() or np.linalg.norm(vector) == 0:
        raise ValueError(f"{text!r}: expected a non-zero direction x,y,z")
    return vector / np.linalg.norm(vector)


def default_up(out: np.ndarray) -> np.ndarray:
    """The world axis most orthogonal to ``out`` among +Y, +Z, +X (a usual 'up')."""
    for axis in ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)):
        if abs(float(np.dot(axis, out))) < 0.9:
            return np.array(axis)
    return np.array((0.0, 1.0, 0.0))


# ---------------------------------------------------------------------------- the face frame
@dataclass(frozen=True)
class FaceFrame:
    """Where a face is and which way it looks.

    center : (3,) float  the middle of the landmarks
    out    : (3,) float  unit direction out of the face (the camera of a frontal view looks along -out)
    up     : (3,) float  unit, orthogonal to ``out``, from chin to brows
    size   : float       the face size (diagonal of the landmarks' bounding box, or of the target's)
    """

    center: np.ndarray
    out: np.ndarray
    up: np.ndarray
    size: float

    @property
    def left(self) -> np.ndarray:
        """(3,) float: towards the subject's left (``up x out``; +X on the template)."""
        return np.cross(self.up, self.out)

    def turned(self, degrees: float) -> np.ndarray:
        """The out direction turned about ``up`` towards the subject's left by ``degrees``."""
        a = np.radians(degrees)
        return np.cos(a) * self.out + np.sin(a) * self.left


def face_frame(landmarks: LandmarkSet | None, vertices: np.ndarray, view: str | None = None) -> FaceFrame:
    """The frame of the face: from ``view`` (``OUT[/UP]``) if given, else from a similarity fit
    of the template's landmarks onto ``landmarks`` (at least 3 of them, not collinear)."""
    v = np.asarray(vertices, dtype=np.float64)
    names = () if landmarks is None else landmarks.names
    if len(names) >= 2:
        points = landmarks.positions
        center = points.mean(axis=0)
        size = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    else:
        center = 0.5 * (v.min(axis=0) + v.max(axis=0))
        size = 0.0
    if len(names) < 8 or size <= 0:
        size = max(size, 0.6 * float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))))
    if view:
        out_text, _, up_text = view.partition("/")
        out = parse_vector(out_text)
        up = parse_vector(up_text) if up_text else default_up(out)
    else:
        from faceapp.core.rigid import similarity_from_points

        template_names, template_points = template_landmarks()
        common = [n for n in template_names if n in names]
        if len(common) < 3:
            raise ValueError("fewer than 3 template landmarks placed: give the view direction (--view OUT[/UP])")
        lookup = {n: i for i, n in enumerate(template_names)}
        fit = similarity_from_points(template_points[[lookup[n] for n in common]], landmarks.as_array(common))
        out = fit.rotation @ np.array([0.0, 0.0, 1.0])
        up = fit.rotation @ np.array([0.0, 1.0, 0.0])
        if len(common) < 8:
            center = fit.apply(template_points.mean(axis=0, keepdims=True))[0]
            size = fit.scale * float(np.linalg.norm(np.ptp(template_points, axis=0)))
    up = up - out * float(up @ out)
    if np.linalg.norm(up) < 1e-9:
        raise ValueError("the up direction is parallel to the view direction")
    return FaceFrame(center=center, out=out, up=up / np.linalg.norm(up), size=size)


def view_for(vertices: np.ndarray, center, out, up, width: float, size: int):
    """An orthographic :class:`OrthoView` of ``size`` pixels showing ``width`` world units around
    ``center``, the camera outside the whole target looking along ``-out``."""
    from faceapp.core.landmark_detection import OrthoView, frame_target

    middle, radius, _ = frame_target(vertices)
    distance = 1.2 * (radius + float(np.linalg.norm(np.asarray(center) - middle))) + 1e-9
    return OrthoView.looking(center, -np.asarray(out, dtype=np.float64), up, width / size, size, distance)


# ---------------------------------------------------------------------------- drawing
def font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def visible_mask(view, depth: np.ndarray, points: np.ndarray, tolerance: float) -> np.ndarray:
    """(m,) bool: the points are in the image and not hidden by the surface.

    Depth test against the surface under the point's pixel, with ``tolerance`` plus the depth
    change to the neighbouring pixels (surfaces seen at a grazing angle, e.g. a profile's nose);
    a point on the silhouette, whose own pixel shows background, is visible."""
    projected = view.project(points)
    h, w = depth.shape
    col = np.floor(projected[:, 0]).astype(int)
    row = np.floor(projected[:, 1]).astype(int)
    out = np.zeros(len(points), bool)
    for i, (c, r, d) in enumerate(zip(col, row, projected[:, 2])):
        if 0 <= c < w and 0 <= r < h:
            own = depth[r, c]
            if not np.isfinite(own):
                out[i] = True
                continue
            patch = depth[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
            slope = float(np.nanmax(np.abs(patch - own)))
            out[i] = d <= own + tolerance + slope
    return out


def draw_landmarks(image, view, depth, names, points, tolerance: float, radius: float = 4.0,
                   labels: str = "index", label_size: int = 12, index_of=None):
    """Draw landmarks on a PIL ``image`` rendered through ``view``: a shaded disc per visible
    landmark (a ring for hidden ones) in its region's colour, labelled by index or name.

    names  : landmark names; points : (m, 3) float positions; depth : the rendering's depth buffer
    labels : "index", "name" or "none"; index_of : name -> number shown (default: position in names)
    """
    from PIL import ImageDraw

    draw = ImageDraw.Draw(image)
    projected = view.project(points)
    shown = visible_mask(view, depth, points, tolerance)
    text_font = font(label_size)
    order = np.argsort(-projected[:, 2])  # far first, near on top
    for i in order:
        x, y = projected[i, 0], projected[i, 1]
        if not (-radius <= x < image.width + radius and -radius <= y < image.height + radius):
            continue
        color = REGION_COLORS[landmark_region(names[i])]
        box = (x - radius, y - radius, x + radius, y + radius)
        if shown[i]:
            draw.ellipse(box, fill=color, outline=(0, 0, 0), width=1)
            hr = max(radius * 0.35, 1.0)
            draw.ellipse((x - radius * 0.45 - hr, y - radius * 0.45 - hr, x - radius * 0.45 + hr,
                          y - radius * 0.45 + hr), fill=(255, 255, 255))
        else:
            draw.ellipse(box, outline=color, width=max(1, int(radius / 3)))
        if labels == "none":
            continue
        number = index_of[names[i]] if index_of else i
        text = str(number) if labels == "index" else f"{number} {names[i]}"
        draw.text((x + radius + 1, y - radius - label_size * 0.6), text, font=text_font,
                  fill=(255, 255, 255) if shown[i] else (170, 170, 170), stroke_width=2, stroke_fill=(0, 0, 0))
    return shown


def draw_edges(image, view, depth, vertices, edges, tolerance: float, min_pixels: float = 0.0,
               vertex_ids: bool = False) -> bool:
    """Draw the visible mesh ``edges`` (e, 2) thinly on ``image`` (a low-poly target's topology
    helps to see lid margins and lip borders); with ``vertex_ids`` also the visible vertex
    indices. Nothing is drawn when the median edge is shorter than ``min_pixels``; returns
    whether anything was drawn."""
    from PIL import Image, ImageDraw

    vertices = np.asarray(vertices, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(edges) == 0:
        return False
    projected = view.project(vertices)
    inside = ((projected[:, 0] >= 0) & (projected[:, 0] < view.width)
              & (projected[:, 1] >= 0) & (projected[:, 1] < view.height))
    edges = edges[inside[edges].any(axis=1)]
    if len(edges) == 0:
        return False
    lengths = np.linalg.norm(projected[edges[:, 0], :2] - projected[edges[:, 1], :2], axis=1)
    if np.median(lengths) < min_pixels:
        return False
    midpoints = 0.5 * (vertices[edges[:, 0]] + vertices[edges[:, 1]])
    shown = visible_mask(view, depth, midpoints, tolerance)
    overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    for (a, b), visible in zip(edges, shown):
        if visible:
            draw.line([tuple(projected[a, :2]), tuple(projected[b, :2])], fill=(20, 20, 60, 110), width=1)
    image.paste(Image.alpha_composite(image.convert("RGBA"), overlay).convert("RGB"))
    if vertex_ids:
        draw = ImageDraw.Draw(image)
        used = np.unique(edges)
        seen = visible_mask(view, depth, vertices[used], tolerance)
        small = font(9)
        for i, visible in zip(used, seen):
            if visible and inside[i]:
                draw.text((projected[i, 0] + 1, projected[i, 1] + 1), str(i), font=small, fill=(190, 230, 255))
    return True


def relief_image(depth: np.ndarray, pixel_size: float, light=(-0.35, 0.75, 0.55), curvature: float = 0.5,
                 smooth: float = 2.0) -> np.ndarray:
    """(h, w, 3) uint8 grey shading computed from the depth buffer alone: a raking light from
    above (``light`` in camera coordinates: x right, y up, z to the viewer) plus the depth's
    Laplacian (ridges bright, creases dark, weighted by ``curvature``; the depth is smoothed by a
    Gaussian of ``smooth`` pixels first), so subtle relief such as
    a lip's vermilion border or a lid margin stands out where plain shading hides it."""
    d = np.asarray(depth, dtype=np.float64)
    empty = ~np.isfinite(d)
    if empty.all():
        return np.zeros(d.shape + (3,), np.uint8)
    from scipy.ndimage import gaussian_filter

    filled = np.where(empty, np.nanmax(d), d)
    if smooth > 0:  # hide the facets of a coarse triangulation
        filled = gaussian_filter(filled, smooth)
    gy, gx = np.gradient(filled, pixel_size)
    normal = np.stack([gx, -gy, np.ones_like(gx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    l = np.asarray(light, dtype=np.float64)
    shade = np.clip(normal @ (l / np.linalg.norm(l)), 0.0, 1.0)
    lap = -(np.roll(filled, 1, 0) + np.roll(filled, -1, 0) + np.roll(filled, 1, 1) + np.roll(filled, -1, 1) - 4 * filled)
    lap /= pixel_size
    scale = np.percentile(np.abs(lap[~empty]), 95) + 1e-12
    value = 0.15 + 0.75 * shade + curvature * 0.25 * np.clip(lap / scale, -1.0, 1.0)
    value = np.clip(value, 0.0, 1.0)
    value[empty] = 0.0
    return (np.repeat(value[..., None], 3, axis=-1) * 255).astype(np.uint8)


def draw_depth_steps(image, depth: np.ndarray, step: float, color=(0, 255, 255)) -> int:
    """Mark the pixels where the depth jumps by more than ``step`` to a neighbour on the near
    side of the jump (a lid over the eyeball, a lip over the mouth gap, a silhouette): such
    steps are where lid margins and lip contact lines are. Returns the number of pixels marked."""
    d = np.where(np.isfinite(depth), depth, np.inf)
    near = np.zeros(d.shape, bool)
    for axis in (0, 1):
        a = np.take(d, np.arange(d.shape[axis] - 1), axis=axis)
        b = np.take(d, np.arange(1, d.shape[axis]), axis=axis)
        both = np.isfinite(a) & np.isfinite(b)
        with np.errstate(invalid="ignore"):
            jump = both & (np.abs(np.where(both, a - b, 0.0)) > step)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, 1)
        near |= np.pad(jump & (a < b), pad)
        pad[axis] = (1, 0)
        near |= np.pad(jump & (b < a), pad)
    if near.any():
        pixels = np.asarray(image).copy()
        pixels[near] = color
        from PIL import Image

        image.paste(Image.fromarray(pixels))
    return int(near.sum())


def caption(image, text: str, size: int = 14):
    from PIL import ImageDraw

    ImageDraw.Draw(image).text((6, 4), text, font=font(size), fill=(255, 255, 255),
                               stroke_width=2, stroke_fill=(0, 0, 0))


# ---------------------------------------------------------------------------- the sheet
CLOSE_UPS = (
    ("right eye and brow", lambda n: n.endswith("_R") and n.startswith(("eye_", "brow_"))),
    ("left eye and brow", lambda n: n.endswith("_L") and n.startswith(("eye_", "brow_"))),
    ("nose", lambda n: landmark_region(n) in ("nose_bridge", "nose_base")),
    ("mouth and chin", lambda n: landmark_region(n) in ("lips", "chin")),
)


def close_up_window(frame: FaceFrame, points: np.ndarray) -> tuple[np.ndarray, float]:
    """(center, width) of a frontal close-up holding ``points`` (k, 3) with a margin."""
    rel = points - frame.center
    u = rel @ frame.left
    v = rel @ frame.up
    cu, cv = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
    extent = max(float(np.ptp(u)), float(np.ptp(v)), 0.15 * frame.size)
    center = frame.center + cu * frame.left + cv * frame.up + float(np.mean(rel @ frame.out)) * frame.out
    return center, 1.35 * extent


@dataclass(frozen=True)
class FitOverlay:
    """A registration result drawn over the target: the conformed coarse template.

    vertices  : (n, 3) float conformed coarse template (target frame)
    edges     : (e, 2) int   its edges
    landmarks : (44, 3) float the template's landmarks on it (template order)
    """

    vertices: np.ndarray
    edges: np.ndarray
    landmarks: np.ndarray


def load_fit_overlay(folder) -> FitOverlay:
    """The overlay of a ``faceapp register`` output folder (its ``conformed_coarse.ply``)."""
    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template

    conformed = load_mesh(Path(folder) / "conformed_coarse.ply").mesh
    coarse = load_template().coarse
    if conformed.n_vertices != coarse.n_vertices:
        raise ValueError(f"{folder}: conformed_coarse.ply has {conformed.n_vertices} vertices, "
                         f"the coarse template {coarse.n_vertices}")
    return FitOverlay(conformed.vertices, conformed.edges, coarse.landmark_positions(conformed.vertices))


def draw_fit(image, view, depth, fit: FitOverlay, names, points, tolerance: float):
    """The conformed template's edges (blue) and, for each landmark, a line from the template's
    landmark on the fit (white cross) to the file's landmark: long lines are landmarks the fit
    could not reach (misplaced, or beyond what the template can take)."""
    from PIL import Image, ImageDraw

    projected = view.project(fit.vertices)
    mid = 0.5 * (fit.vertices[fit.edges[:, 0]] + fit.vertices[fit.edges[:, 1]])
    shown = visible_mask(view, depth, mid, tolerance)
    overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    for (a, b), visible in zip(fit.edges, shown):
        if visible:
            draw.line([tuple(projected[a, :2]), tuple(projected[b, :2])], fill=(60, 120, 255, 120), width=1)
    template_names, _ = template_landmarks()
    lookup = {n: i for i, n in enumerate(template_names)}
    for name, point in zip(names, points):
        if name not in lookup:
            continue
        q = fit.landmarks[lookup[name]]
        (x0, y0, _), (x1, y1, _) = view.project(np.stack([q, point]))
        if visible_mask(view, depth, q[None], tolerance)[0]:
            draw.line([(x0, y0), (x1, y1)], fill=(255, 255, 255, 230), width=1)
            draw.line([(x0 - 3, y0), (x0 + 3, y0)], fill=(255, 255, 255, 255), width=1)
            draw.line([(x0, y0 - 3), (x0, y0 + 3)], fill=(255, 255, 255, 255), width=1)
    image.paste(Image.alpha_composite(image.convert("RGBA"), overlay).convert("RGB"))


def render_sheet(mesh: Mesh, landmarks: LandmarkSet, title: str = "", view: str | None = None,
                 panel: int = 360, fit: FitOverlay | None = None):
    """The check sheet as a PIL image: 4 whole-face views, 4 close-ups and a legend (with
    ``fit``, the registration drawn over every view)."""
    from PIL import Image, ImageDraw

    from faceapp.io.render_views import ViewRenderer

    frame = face_frame(landmarks, mesh.vertices, view)
    names, points = landmarks.names, landmarks.positions
    template_names, _ = template_landmarks()
    index_of = {n: (template_names.index(n) if n in template_names else i) for i, n in enumerate(names)}
    tolerance = 0.02 * frame.size
    whole = [("3/4 right", frame.turned(-40)), ("front", frame.out), ("3/4 left", frame.turned(40)),
             ("right profile", frame.turned(-90))]
    tiles = []
    with ViewRenderer(mesh, size=panel) as renderer:
        for label, out in whole:
            v = view_for(mesh.vertices, frame.center, out, frame.up, 1.7 * frame.size, panel)
            image, depth = renderer.render(v)
            tile = Image.fromarray(image)
            if fit is not None:
                draw_fit(tile, v, depth, fit, names, points, tolerance + v.pixel_size)
            draw_landmarks(tile, v, depth, names, points, tolerance + v.pixel_size, radius=3.5,
                           label_size=11, index_of=index_of)
            caption(tile, label)
            tiles.append(tile)
        for label, chooser in CLOSE_UPS:
            chosen = [i for i, n in enumerate(names) if chooser(n)]
            if not chosen:
                tile = Image.new("RGB", (panel, panel))
                caption(tile, f"{label}: none placed")
                tiles.append(tile)
                continue
            center, width = close_up_window(frame, points[chosen])
            v = view_for(mesh.vertices, center, frame.out, frame.up, width, panel)
            image, depth = renderer.render(v)
            tile = Image.fromarray(image)
            if mesh.n_vertices <= LOW_POLY:  # a low-poly target's edges show where its features are
                draw_edges(tile, v, depth, mesh.vertices, mesh.edges, tolerance + v.pixel_size, min_pixels=8.0)
            draw_depth_steps(tile, depth, 0.01 * frame.size + 2 * v.pixel_size)
            if fit is not None:
                draw_fit(tile, v, depth, fit, names, points, tolerance + v.pixel_size)
            draw_landmarks(tile, v, depth, names, points, tolerance + v.pixel_size, radius=5.0,
                           label_size=14, index_of=index_of)
            caption(tile, label)
            tiles.append(tile)
    columns = 4
    legend_rows = 12
    legend_height = 18 * legend_rows + 30
    sheet = Image.new("RGB", (columns * panel, 2 * panel + legend_height + 26), (24, 24, 24))
    for k, tile in enumerate(tiles):
        sheet.paste(tile, ((k % columns) * panel, 26 + (k // columns) * panel))
    draw = ImageDraw.Draw(sheet)
    draw.text((8, 5), title or "landmarks", font=font(15), fill=(255, 255, 255))
    top = 26 + 2 * panel + 8
    order = sorted(range(len(names)), key=lambda i: index_of[names[i]])
    column_width = columns * panel // 4
    for k, i in enumerate(order):
        x = 10 + (k // legend_rows) * column_width
        y = top + (k % legend_rows) * 18
        color = REGION_COLORS[landmark_region(names[i])]
        draw.ellipse((x, y + 3, x + 10, y + 13), fill=color)
        draw.text((x + 16, y), f"{index_of[names[i]]:2d} {names[i]}", font=font(13), fill=(230, 230, 230))
    missing = [n for n in template_names if n not in names]
    note = ("filled disc: visible, ring: hidden by the surface; front = the face's own frontal direction"
            + (f"; MISSING: {', '.join(missing)}" if missing else ""))
    draw.text((10, top + legend_rows * 18 + 4), note, font=font(12), fill=(200, 200, 200))
    return sheet


def save_png(image, path, colors: int = 192) -> Path:
    """Write a PIL image as a compact palette PNG (atomically)."""
    import io

    from faceapp.io.atomic import atomic_write_bytes

    buffer = io.BytesIO()
    image.convert("RGB").quantize(colors=colors, method=2, dither=0).save(buffer, format="PNG", optimize=True)
    return atomic_write_bytes(path, buffer.getvalue())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m faceapp.tools.landmark_sheet", description=__doc__.split("\n\n")[0])
    parser.add_argument("target", help="mesh / point-cloud file, or a shared target folder name")
    parser.add_argument("landmarks", help="faceapp landmark file (target coordinates)")
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--view", help="direction out of the face, optionally /up: +z, -y/+z, 0,0.2,1/0,1,0")
    parser.add_argument("--panel", type=int, default=360, help="pixels per view (default 360)")
    parser.add_argument("--fit", metavar="DIR", help="a `faceapp register` output folder: draw the conformed "
                                                     "template and each landmark's fit residual over the views")
    args = parser.parse_args(argv)
    from faceapp.errors import FaceappError
    from faceapp.io.landmarks import read_landmarks

    try:
        path, mesh = load_target_mesh(args.target)
        landmarks = read_landmarks(args.landmarks)
        title = f"{path.name}  ({mesh.n_vertices} vertices)  -  {Path(args.landmarks).name}: {len(landmarks)} landmarks"
        fit = load_fit_overlay(args.fit) if args.fit else None
        if fit is not None:
            title += f"  -  fit: {Path(args.fit).name} (blue: conformed template, white: template landmark -> file landmark)"
        sheet = render_sheet(mesh, landmarks, title=title, view=args.view, panel=args.panel, fit=fit)
    except (FaceappError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    written = save_png(sheet, args.out)
    print(f"wrote {written} ({written.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
