"""MP4 export: exact frame count and fps read back with imageio, camera framing, atomicity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from faceapp.core.animation import BlendshapeEvaluator
from faceapp.errors import ExportCancelled, ExportError
from faceapp.io.export_video import default_up, estimate_front, frame_camera, read_video_properties, write_video
from faceapp.pipeline.export import clip_shape_weights
from tools.ict_face import NARROW_VERTICES, emotion_case


@pytest.fixture(scope="module")
def animated():
    mesh, names, deltas, clips = emotion_case()
    clip = clips["surprise"].with_timing(fps=15, frames=7)
    _, weights = clip_shape_weights(clip, names)
    return mesh, BlendshapeEvaluator(mesh.vertices, deltas).frames(weights), deltas


@pytest.mark.parametrize("fps, frames", [(15, 7), (24, 30)])
def test_video_has_exactly_the_frames_and_fps_asked(animated, tmp_path, fps, frames):
    mesh, clip_frames, _ = animated
    sequence = [clip_frames[i % len(clip_frames)] for i in range(frames)]
    path = tmp_path / "surprise.mp4"
    summary = write_video(path, mesh, sequence, fps=fps, front=(0, 0, 1), size=(160, 160))
    assert (summary.frames, summary.fps, summary.size) == (frames, fps, (160, 160))
    assert read_video_properties(path) == (frames, float(fps))


def test_the_camera_frames_the_face(animated, tmp_path):
    import imageio.v2 as imageio

    mesh, clip_frames, _ = animated
    path = tmp_path / "face.mp4"
    focus = mesh.vertices[:NARROW_VERTICES]
    write_video(path, mesh, clip_frames[:2], fps=10, front=(0, 0, 1), up=(0, 1, 0), focus=focus, size=(240, 208))
    reader = imageio.get_reader(str(path), format="FFMPEG")
    image = reader.get_data(0).astype(int)
    reader.close()
    assert image.shape == (208, 240, 3)
    background = np.array([0.93, 0.93, 0.93]) * 255
    face = np.abs(image - background).max(axis=2) > 24
    rows, cols = np.flatnonzero(face.any(axis=1)), np.flatnonzero(face.any(axis=0))
    height, width = rows[-1] - rows[0], cols[-1] - cols[0]
    assert max(height / 208, width / 240) > 0.55, "the face is too small in the picture"
    assert abs((rows[0] + rows[-1]) / 2 - 104) < 0.12 * 208 and abs((cols[0] + cols[-1]) / 2 - 120) < 0.12 * 240
    # skin colour, not a black or blank frame
    assert image[face].mean(axis=0)[0] > image[face].mean(axis=0)[2]


def test_frame_camera_sees_the_whole_box():
    points = np.random.default_rng(6).uniform([-3, -8, 0], [5, 4, 2], size=(500, 3)) * 37.0
    front = np.array([0.3, 0.2, -1.0])
    pose = frame_camera(points, front, up=(0, 1, 0), aspect=1.5)
    position, focal = np.array(pose.position), np.array(pose.focal_point)
    view = (focal - position) / np.linalg.norm(focal - position)
    assert np.allclose(view, -front / np.linalg.norm(front))
    up = np.array(pose.up)
    assert abs(up @ view) < 1e-12
    right = np.cross(view, up)
    rel = points - position
    depth = rel @ view
    assert depth.min() > 0
    half = math.radians(pose.view_angle) / 2
    assert np.all(np.abs(rel @ up) / depth < math.tan(half))
    assert np.all(np.abs(rel @ right) / depth < 1.5 * math.tan(half))


def test_front_and_up_fallbacks(animated):
    mesh, _, deltas = animated
    motion = np.linalg.norm(deltas, axis=2).sum(axis=0)
    front = estimate_front(mesh, motion)
    assert front @ [0, 0, 1] > 0.9  # the ICT face looks along +Z
    assert np.allclose(estimate_front(mesh), [0, 0, 1])
    assert np.allclose(default_up([0, 0, 1]), [0, 1, 0])
    assert np.allclose(default_up([0, -1, 0]), [0, 0, 1])  # a Z-up face looking along -Y


def test_video_export_is_atomic_and_cancellable(animated, tmp_path):
    mesh, clip_frames, _ = animated
    path = tmp_path / "clip.mp4"
    path.write_bytes(b"previous video")
    done = []
    with pytest.raises(ExportCancelled):
        write_video(path, mesh, clip_frames, fps=10, front=(0, 0, 1), size=(64, 64),
                    progress=lambda d, t, m: done.append(d), cancel=lambda: len(done) >= 2)
    assert path.read_bytes() == b"previous video"
    assert [p.name for p in tmp_path.iterdir()] == ["clip.mp4"]

    def broken():
        yield clip_frames[0]
        raise RuntimeError("evaluation failed")

    with pytest.raises(RuntimeError, match="evaluation failed"):
        write_video(path, mesh, broken(), fps=10, count=3, front=(0, 0, 1), size=(64, 64))
    assert path.read_bytes() == b"previous video"
    assert [p.name for p in tmp_path.iterdir()] == ["clip.mp4"]
    with pytest.raises(ExportError, match="fps must be positive"):
        write_video(path, mesh, clip_frames, fps=0)
    with pytest.raises(ExportError, match="too small"):
        write_video(path, mesh, clip_frames, fps=10, size=(8, 8))


def test_point_cloud_video(animated, tmp_path):
    from faceapp.core.mesh import Mesh

    mesh, clip_frames, _ = animated
    cloud = Mesh.points(mesh.vertices[::5])
    path = tmp_path / "cloud.mp4"
    write_video(path, cloud, [f[::5] for f in clip_frames[:3]], fps=8, count=3, front=(0, 0, 1), size=(96, 96))
    assert read_video_properties(path) == (3, 8.0)
