"""The export job: animate the target with emotion clips and write glb, frames, video and curves.

:func:`export_animation` is what ``faceapp run``, the demo and the GUI's export dialog call.
Everything is built in a hidden staging folder inside ``out_dir`` and moved into place only
when every requested format is complete, so a failure or a cancellation leaves ``out_dir``
exactly as it was. Layout of ``out_dir``::

    <name>.glb                       neutral + one morph target per shape + one animation per clip
    frames/<clip>/frame_0001.obj     (and .ply) every frame, the target's own topology and order
    video/<clip>.mp4                 off-screen render, exactly ``frames`` frames at ``fps``
    curves/<clip>.csv, curves.json   the sampled AU curves (and their parameters)
    shapes/<shape>.obj               every shape at full weight on the target (indirect mode)

Indirect mode (the default) blends the target deltas per frame. Direct mode builds each frame
on the source and transfers it with ``frame_transfer``; its glb then holds one morph target
per clip frame (``<clip>/frame_0001`` ...) and each animation steps through its own frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from faceapp.core.animation import MODES, BlendshapeEvaluator, DirectEvaluator, FrameTransfer, shape_weight_matrix
from faceapp.core.curves import Clip
from faceapp.core.mesh import Mesh
from faceapp.errors import ExportError
from faceapp.io.export_support import Cancel, check_cancelled, safe_file_stem, staging_folder

EXPORT_FORMATS = ("glb", "frames", "video", "curves", "shapes")
ExportProgress = Callable[[float, str], None]
"""``progress(fraction in [0, 1], message)``."""


@dataclass
class ExportResult:
    """What :func:`export_animation` wrote (paths are final, inside ``out_dir``)."""

    out_dir: Path
    files: dict[str, list[Path]] = field(default_factory=dict)   # format -> files
    seconds: dict[str, float] = field(default_factory=dict)      # format -> wall time
    details: dict[str, object] = field(default_factory=dict)     # format -> summary (glb sizes ...)


def au_combinations(template=None) -> dict[str, dict[str, float]]:
    """{AU key: {source shape: weight}} of the template's AU table (default: the shipped template)."""
    if template is None:
        from faceapp.io.template import load_template

        template = load_template()
    return {entry.key: dict(entry.shapes) for entry in template.aus}


def clip_shape_weights(clip: Clip, shape_names: Sequence[str],
                       combinations: Mapping[str, Mapping[str, float]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(times (f,), shape weights (f, k)) of a clip: its AU curves sampled and mapped to the shapes.

    ``combinations`` defaults to the shipped template's AU table when a key is not a shape name.
    """
    if combinations is None and _needs_shape_mapping(clip.keys, shape_names):
        combinations = au_combinations()
    times, au_weights = clip.sample()
    matrix = shape_weight_matrix(clip.keys, shape_names, combinations)
    return times, au_weights @ matrix


class _Progress:
    """Turns per-step counts into one overall fraction."""

    def __init__(self, callback: ExportProgress | None, total: float):
        self.callback, self.total, self.done = callback, max(total, 1.0), 0.0

    def step(self, amount: float, message: str) -> None:
        self.done += amount
        if self.callback is not None:
            self.callback(min(self.done / self.total, 1.0), message)

    def sub(self, weight_per_unit: float):
        """A ``progress(done, total, message)`` hook for an exporter, adding ``weight_per_unit`` per unit."""
        state = {"last": 0}

        def hook(done: int, total: int, message: str) -> None:
            self.step((done - state["last"]) * weight_per_unit, message)
            state["last"] = done

        return hook


def _needs_shape_mapping(keys: Iterable[str], shape_names: Sequence[str]) -> bool:
    names = set(shape_names)
    return any(key not in names for key in keys)


def export_animation(target_mesh: Mesh, shape_names: Sequence[str], target_deltas, clips: Mapping[str, Clip] | Iterable[Clip],
                     out_dir, formats: Iterable[str] = EXPORT_FORMATS, fps: float | None = None,
                     frames: int | None = None, progress: ExportProgress | None = None,
                     cancel: Cancel | None = None, *, mode: str = "indirect", source_deltas=None,
                     frame_transfer: FrameTransfer | None = None, combinations=None,
                     frame_formats: Iterable[str] = ("obj", "ply"), curve_formats: Iterable[str] = ("csv", "json"),
                     front=None, up=None, focus=None, video_size=(720, 720), name: str = "face") -> ExportResult:
    """Animate ``target_mesh`` with ``clips`` and write the requested ``formats`` into ``out_dir``.

    target_mesh   : the user's target (its own topology and vertex order)
    shape_names   : k shape names (source shapes such as ``mouthSmile_L``, or AU keys)
    target_deltas : (k, N, 3) float per-shape deltas on the target (indirect mode; the glb's
                    morph targets); may be None in direct mode
    clips         : {name: Clip} or Clips; their AU keys are shape names or template AU keys
                    (mapped to shapes with ``combinations``, default the template's AU table)
    formats       : subset of ``EXPORT_FORMATS`` (frames and shapes in ``frame_formats``)
    fps, frames   : override every clip's own frame rate / frame count
    progress      : ``progress(fraction, message)``; cancel: ``cancel() -> bool`` polled often
    mode          : "indirect" (default) or "direct" (needs ``source_deltas`` (k, n, 3) and
                    ``frame_transfer(source (n, 3)) -> target (N, 3)``)
    front, up, focus : video camera (see :func:`faceapp.io.export_video.write_video`)
    Raises ExportError (ExportCancelled when cancelled); nothing is left half-written.
    """
    from faceapp.io.export_curves import write_curves
    from faceapp.io.export_frames import write_frames, write_shapes
    from faceapp.io.export_gltf import write_glb
    from faceapp.io.export_video import write_video

    formats = tuple(dict.fromkeys(f.lower() for f in formats))
    unknown = [f for f in formats if f not in EXPORT_FORMATS]
    if unknown or not formats:
        raise ExportError(f"export formats must be among {', '.join(EXPORT_FORMATS)}, got {', '.join(unknown) or 'none'}")
    if mode not in MODES:
        raise ExportError(f"animation mode must be one of {', '.join(MODES)}, got {mode!r}")
    clip_list = list(clips.values()) if isinstance(clips, Mapping) else list(clips)
    if not clip_list:
        raise ExportError("no clips to export")
    if fps is not None or frames is not None:
        clip_list = [clip.with_timing(fps, frames) for clip in clip_list]
    clip_map = {clip.name: clip for clip in clip_list}
    if len(clip_map) != len(clip_list):
        raise ExportError("two clips have the same name")
    stems = {clip.name: safe_file_stem(clip.name) for clip in clip_list}
    if len(set(stems.values())) != len(stems):
        raise ExportError("two clip names map to the same file name: " + ", ".join(stems))
    shape_names = tuple(shape_names)
    if combinations is None and any(_needs_shape_mapping(c.keys, shape_names) for c in clip_list):
        combinations = au_combinations()

    # evaluator: indirect blends target deltas, direct transfers every source frame
    if mode == "indirect":
        if target_deltas is None:
            raise ExportError("indirect animation needs the target deltas of every shape")
        target_deltas = np.asarray(target_deltas)
        evaluator = BlendshapeEvaluator(target_mesh.vertices, target_deltas)
    else:
        if source_deltas is None or frame_transfer is None:
            raise ExportError("direct animation needs the source deltas and a frame transfer")
        evaluator = DirectEvaluator(target_mesh.vertices, source_deltas, frame_transfer)
    if evaluator.n_shapes != len(shape_names):
        raise ExportError(f"{len(shape_names)} shape names for {evaluator.n_shapes} shapes")

    weights = {clip.name: clip_shape_weights(clip, shape_names, combinations) for clip in clip_list}
    n_frames = sum(clip.frames for clip in clip_list)
    needs_frames = "frames" in formats or "video" in formats or (mode == "direct" and "glb" in formats)
    units = {"evaluate": n_frames if needs_frames else 0, "glb": max(n_frames // 4, 1),
             "frames": n_frames, "video": 3 * n_frames, "curves": 1, "shapes": max(len(shape_names) // 4, 1)}
    tracker = _Progress(progress, units["evaluate"] + sum(units[f] for f in formats))
    result = ExportResult(out_dir=Path(out_dir))
    glb_name = f"{safe_file_stem(name)}.glb"
    motion = None  # per-vertex movement, to guess the video's front when none is given
    if target_deltas is not None and "video" in formats and front is None:
        motion = np.linalg.norm(np.asarray(target_deltas, dtype=np.float32), axis=2).sum(axis=0)

    frame_files: list[Path] = []
    video_files: list[Path] = []
    seconds = {name: 0.0 for name in ("evaluate", *formats)}
    with staging_folder(out_dir) as staging:
        if "glb" in formats and mode == "indirect":  # needs no frames: write it first
            check_cancelled(cancel)
            start = time.perf_counter()
            animations = {clip.name: weights[clip.name] for clip in clip_list}
            summary = write_glb(staging / glb_name, target_mesh, shape_names, target_deltas, animations, name=name)
            seconds["glb"] += time.perf_counter() - start
            tracker.step(units["glb"], "wrote the glb")
        if "frames" in formats:
            (staging / "frames").mkdir()
        if "video" in formats:
            (staging / "video").mkdir()
        direct_frames: dict[str, np.ndarray] = {}
        for clip in clip_list:  # one clip's frames in memory at a time
            if not needs_frames:
                break
            check_cancelled(cancel)
            start = time.perf_counter()
            evaluated = _evaluate(evaluator, weights[clip.name][1], cancel)
            seconds["evaluate"] += time.perf_counter() - start
            tracker.step(clip.frames, f"evaluated {clip.name}")
            if "frames" in formats:
                start = time.perf_counter()
                written = write_frames(staging / "frames" / stems[clip.name], target_mesh, evaluated, clip.frames,
                                       frame_formats, fps=clip.fps, metadata={"clip": clip.name, "mode": mode},
                                       progress=tracker.sub(1.0), cancel=cancel)
                frame_files += [result.out_dir / "frames" / stems[clip.name] / p.name for p in written]
                seconds["frames"] += time.perf_counter() - start
            if "video" in formats:
                start = time.perf_counter()
                if motion is None and front is None:
                    motion = np.linalg.norm(evaluated - evaluator.neutral, axis=2).sum(axis=0)
                video_path = staging / "video" / f"{stems[clip.name]}.mp4"
                write_video(video_path, target_mesh, evaluated, clip.fps, clip.frames, front=front, up=up,
                            focus=focus, motion=motion, size=video_size, progress=tracker.sub(3.0), cancel=cancel)
                video_files.append(result.out_dir / "video" / video_path.name)
                seconds["video"] += time.perf_counter() - start
            if mode == "direct" and "glb" in formats:
                direct_frames[clip.name] = evaluated
            del evaluated
        if "glb" in formats and mode == "direct":
            check_cancelled(cancel)
            start = time.perf_counter()
            target_names, frame_deltas, animations = _frame_targets(clip_list, direct_frames, evaluator.neutral)
            direct_frames.clear()
            summary = write_glb(staging / glb_name, target_mesh, target_names, frame_deltas, animations, name=name)
            seconds["glb"] += time.perf_counter() - start
            tracker.step(units["glb"], "wrote the glb")
        if "shapes" in formats:
            if target_deltas is None:
                raise ExportError("the shapes export needs the target deltas of every shape")
            start = time.perf_counter()
            written = write_shapes(staging / "shapes", target_mesh, shape_names, target_deltas, frame_formats,
                                   progress=tracker.sub(units["shapes"] / max(len(shape_names), 1)), cancel=cancel)
            result.files["shapes"] = [result.out_dir / "shapes" / p.name for p in written]
            seconds["shapes"] += time.perf_counter() - start
        if "curves" in formats:
            check_cancelled(cancel)
            start = time.perf_counter()
            written = write_curves(staging / "curves", clip_map, curve_formats, cancel=cancel)
            result.files["curves"] = [result.out_dir / "curves" / p.name for p in written]
            seconds["curves"] += time.perf_counter() - start
            tracker.step(units["curves"], "wrote the curves")
        check_cancelled(cancel)
    if "glb" in formats:
        result.files["glb"] = [result.out_dir / glb_name]
        result.details["glb"] = {"vertices": summary.n_vertices, "triangles": summary.n_triangles,
                                 "morph_targets": summary.n_targets, "sparse_targets": summary.n_sparse_targets,
                                 "animations": list(summary.animations), "bytes": summary.n_bytes}
    if "frames" in formats:
        result.files["frames"] = frame_files
    if "video" in formats:
        result.files["video"] = video_files
    result.seconds = {key: value for key, value in seconds.items() if key != "evaluate" or needs_frames}
    return result


def _evaluate(evaluator, weights: np.ndarray, cancel: Cancel | None) -> np.ndarray:
    """(f, N, 3) float32 frames; direct mode checks for cancellation between frames."""
    if isinstance(evaluator, BlendshapeEvaluator):
        return evaluator.frames(weights)
    out = np.empty((len(weights), evaluator.n_vertices, 3), dtype=np.float32)
    for i, row in enumerate(weights):
        check_cancelled(cancel)
        evaluator.frame(row, out=out[i])
    return out


def _frame_targets(clips: Sequence[Clip], evaluated: Mapping[str, np.ndarray], neutral: np.ndarray):
    """Direct mode's glb content: one morph target per clip frame and one-hot weight tracks."""
    names, deltas, spans = [], [], []
    for clip in clips:
        frames = evaluated[clip.name]
        spans.append((clip, len(names), len(frames)))
        names += [f"{clip.name}/frame_{i + 1:04d}" for i in range(len(frames))]
        deltas.append(frames - neutral)
    all_deltas = np.concatenate(deltas) if deltas else np.zeros((0,) + neutral.shape, np.float32)
    animations = {}
    for clip, first, count in spans:
        track = np.zeros((count, len(names)), dtype=np.float32)
        track[np.arange(count), first + np.arange(count)] = 1.0
        animations[clip.name] = (clip.times, track)
    return names, all_deltas, animations
