"""An MP4 video of an animated target, rendered off-screen with pyvista (EGL, no X server).

One video per clip: every frame is rendered from a fixed camera that frames the face and
encoded with H.264 (imageio-ffmpeg, yuv420p, so every player opens it) at exactly the frame
rate and frame count asked for. The camera looks at the face from the front: ``front`` is
the direction from the face towards the viewer (for the template: its +Z axis carried into
the target's frame by the registration) and ``focus`` the points to frame (the placed
landmarks or the face region); without them it frames the whole mesh and, if the caller
gives the per-vertex motion of the animation, looks along the mean normal of the vertices
that move most (the face is what moves), else along +Z. Normals are recomputed for every
frame so shading follows the expression.

This module (with ``faceapp/io/render*.py``) is allowed to import pyvista; it never imports Qt.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import ExportError
from faceapp.io.export_support import Cancel, Progress, check_cancelled, report

DEFAULT_SIZE = (720, 720)
SKIN = (0.85, 0.72, 0.62)
BACKGROUND = (0.93, 0.93, 0.93)
VIEW_ANGLE = 30.0  # degrees, vertical field of view


@dataclass(frozen=True)
class CameraPose:
    """position, focal point and up vector of a perspective camera (each (3,) float)."""

    position: tuple[float, float, float]
    focal_point: tuple[float, float, float]
    up: tuple[float, float, float]
    view_angle: float = VIEW_ANGLE


def _unit(vector, name: str) -> np.ndarray:
    v = np.asarray(vector, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-12:
        raise ValueError(f"{name} must be a non-zero finite 3-vector, got {vector!r}")
    return v / np.linalg.norm(v)


def estimate_front(mesh: Mesh, motion=None) -> np.ndarray:
    """(3,) float: a guess of the direction the face looks to, for when the caller has none.

    motion : (N,) float per-vertex amount of movement (e.g. the summed delta lengths); the
    motion-weighted mean vertex normal is used when it is clearly non-zero, else +Z.
    """
    if motion is not None:
        weights = np.asarray(motion, dtype=np.float64).reshape(-1)
        if len(weights) == mesh.n_vertices and weights.sum() > 0:
            mean = (mesh.vertex_normal_estimate * weights[:, None]).sum(axis=0) / weights.sum()
            if np.linalg.norm(mean) > 0.2:
                return mean / np.linalg.norm(mean)
    return np.array([0.0, 0.0, 1.0])


def default_up(front) -> np.ndarray:
    """(3,) float: the world axis (+Y, else +Z, else +X) most perpendicular to ``front``."""
    front = _unit(front, "front")
    for axis in (np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
        if abs(front @ axis) < 0.9:
            return axis
    return np.array([0.0, 1.0, 0.0])


def frame_camera(points, front, up=None, aspect: float = 1.0, margin: float = 1.08,
                 view_angle: float = VIEW_ANGLE) -> CameraPose:
    """A camera in front of ``points`` (m, 3), as close as it can be while seeing all of them.

    front : (3,) float  direction from the points towards the camera
    up    : (3,) float  screen up (made perpendicular to ``front``; default :func:`default_up`)
    aspect: width / height of the image
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise ValueError("no points to frame")
    front = _unit(front, "front")
    up = default_up(front) if up is None else _unit(up, "up")
    up = up - (up @ front) * front
    if np.linalg.norm(up) < 1e-9:
        up = default_up(front)
        up = up - (up @ front) * front
    up /= np.linalg.norm(up)
    low, high = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (low + high)
    right = np.cross(up, front)
    relative = points - centre
    along, lateral, vertical = relative @ front, np.abs(relative @ right), np.abs(relative @ up)
    tan_vertical = math.tan(math.radians(view_angle) / 2)
    tan_horizontal = tan_vertical * aspect
    # the nearest camera distance at which every point is inside the frustum (with a margin)
    needed = along + margin * np.maximum(vertical / tan_vertical, lateral / tan_horizontal)
    extent = max(float(np.linalg.norm(high - low)), 1e-12)
    distance = max(float(needed.max()), float(along.max()) + 0.05 * extent)
    position = centre + distance * front
    return CameraPose(tuple(position), tuple(centre), tuple(up), view_angle)


@dataclass(frozen=True)
class VideoSummary:
    path: Path
    frames: int
    fps: float
    size: tuple[int, int]


def _even_size(size) -> tuple[int, int]:
    width, height = (int(s) for s in size)
    if width < 16 or height < 16:
        raise ExportError(f"video size {width}x{height} is too small (at least 16x16)")
    # H.264 in yuv420p wants sizes divisible by 16 (imageio-ffmpeg would resize otherwise)
    return (width + 15) // 16 * 16, (height + 15) // 16 * 16


def write_video(path, mesh: Mesh, frames: Iterable[np.ndarray], fps: float, count: int | None = None, *,
                front=None, up=None, focus=None, motion=None, size=DEFAULT_SIZE, color=SKIN,
                background=BACKGROUND, quality: int = 8, progress: Progress | None = None,
                cancel: Cancel | None = None) -> VideoSummary:
    """Render ``frames`` of ``mesh`` off-screen and write an H.264 MP4 to ``path`` atomically.

    frames : (f, N, 3) array or iterable of (N, 3) positions (``count`` = its length if it has none)
    fps    : frames per second written into the file
    front  : (3,) float direction from the face to the camera (see the module docstring)
    up     : (3,) float screen up
    focus  : (m, 3) float points to frame (landmarks, face region); default all vertices
    motion : (N,) float per-vertex movement, used to guess ``front`` when it is not given
    size   : (width, height) in pixels, rounded up to multiples of 16
    quality: imageio-ffmpeg quality 0-10 (10 best)
    """
    import imageio_ffmpeg
    import pyvista as pv

    from faceapp.core.geometry import vertex_normals
    from faceapp.io.atomic import atomic_output

    fps = float(fps)
    if not math.isfinite(fps) or fps <= 0:
        raise ExportError(f"fps must be positive, got {fps:g}")
    if count is None:
        count = len(frames)  # type: ignore[arg-type]
    if count < 1:
        raise ExportError("a video needs at least one frame")
    path = Path(path)
    if not path.parent.is_dir():
        raise ExportError(f"{path}: the folder {path.parent} does not exist")
    width, height = _even_size(size)
    front = estimate_front(mesh, motion) if front is None else _unit(front, "front")
    camera = frame_camera(mesh.vertices if focus is None else focus, front, up, aspect=width / height)

    if mesh.is_points:
        poly = pv.PolyData(mesh.vertices.copy())
    else:
        tri = mesh.triangles
        cells = np.hstack([np.full((len(tri), 1), 3, dtype=np.int64), tri]).ravel()
        poly = pv.PolyData(mesh.vertices.copy(), cells)
        poly.point_data["Normals"] = vertex_normals(mesh.vertices, tri)
        poly.point_data.active_normals_name = "Normals"
    plotter = pv.Plotter(off_screen=True, window_size=(width, height))
    written = 0
    try:
        plotter.disable_anti_aliasing()
        plotter.ren_win.SetMultiSamples(0)  # MSAA is very slow in software GL; the video is still clean
        plotter.set_background(background)
        if mesh.is_points:
            point_size = max(2.0, 0.004 * min(width, height))
            plotter.add_mesh(poly, color=color, style="points", point_size=point_size,
                             render_points_as_spheres=True)
        else:
            actor = plotter.add_mesh(poly, color=color, smooth_shading=False, specular=0.15, specular_power=20)
            actor.prop.interpolation = "phong"  # with our per-frame "Normals" (no VTK normals filter copy)
        plotter.camera.position = camera.position
        plotter.camera.focal_point = camera.focal_point
        plotter.camera.up = camera.up
        plotter.camera.view_angle = camera.view_angle
        plotter.reset_camera_clipping_range()
        with atomic_output(path) as temp:
            writer = imageio_ffmpeg.write_frames(
                str(temp), (width, height), fps=fps, codec="libx264", pix_fmt_in="rgb24",
                pix_fmt_out="yuv420p", quality=quality, macro_block_size=16,
                ffmpeg_log_level="error", output_params=["-f", "mp4"])
            writer.send(None)
            try:
                for index, positions in enumerate(frames):
                    check_cancelled(cancel)
                    if index >= count:
                        raise ExportError(f"more frames than the {count} announced")
                    positions = np.asarray(positions, dtype=np.float64)
                    if positions.shape != mesh.vertices.shape:
                        raise ExportError(f"frame {index + 1} has shape {positions.shape}, "
                                          f"the target {mesh.vertices.shape}")
                    poly.points = positions
                    if not mesh.is_points:
                        poly.point_data["Normals"] = vertex_normals(positions, tri)
                    plotter.reset_camera_clipping_range()
                    plotter.ren_win.Render()
                    image = plotter.screenshot(return_img=True)
                    writer.send(np.ascontiguousarray(image[:height, :width, :3]))
                    written += 1
                    report(progress, written, count, f"video frame {written}/{count}")
            finally:
                writer.close()
            if written != count:
                raise ExportError(f"got {written} frames, expected {count}")
            check_cancelled(cancel)
    except OSError as error:
        raise ExportError(f"{path}: cannot write the video ({error.strerror or error})") from None
    finally:
        plotter.close()
    return VideoSummary(path, written, fps, (width, height))


def read_video_properties(path) -> tuple[int, float]:
    """(frame count, fps) of a video file, read back with imageio (decodes every frame)."""
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(path), format="FFMPEG")
    try:
        return int(reader.count_frames()), float(reader.get_meta_data()["fps"])
    finally:
        reader.close()
