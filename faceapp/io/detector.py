"""The 2D face-landmark detector: MediaPipe's BlazeFace + Face Mesh models run on LiteRT.

Two TensorFlow Lite models shipped in ``resources/detector/`` (Apache-2.0, from the
``mediapipe`` 0.10.21 wheel; see its README and docs/adr/0007-landmark-detection.md):

- ``face_detection_short_range.tflite`` (BlazeFace short range): 128 x 128 RGB in [-1, 1],
  896 SSD anchors, a box and six key points (eyes, nose tip, mouth, ear tragions) per anchor;
- ``face_landmark.tflite`` (Face Mesh): a 192 x 192 RGB crop in [0, 1] around the face,
  rotated so the eyes are level; 468 points (x, y in crop pixels, z relative depth in the
  same scale) and a face-presence logit.

The graph around them is MediaPipe's ``face_landmark_front_cpu`` written out in numpy:
letterbox -> detector -> weighted non-maximum suppression -> rotated square region 1.5x the
box -> landmarks -> (once more) region from the landmarks -> landmarks. Images are
``(h, w, 3) uint8`` RGB, row 0 at the top; points come back in image pixels (x right, y
down, the top-left corner of the image at (0, 0)).
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from faceapp.errors import FaceappError

DETECTOR_MODEL = "face_detection_short_range.tflite"
LANDMARK_MODEL = "face_landmark.tflite"
N_MESH_POINTS = 468

_DETECTOR_SIZE = 128
_LANDMARK_SIZE = 192
_ROI_SCALE = 1.5                # MediaPipe's RectTransformationCalculator scale for faces
_NMS_IOU = 0.3
_MIN_DETECTION_SCORE = 0.5
# Face Mesh points that define the roll of a landmark-based region: the outer eye corners
# (MediaPipe's face_landmarks_to_roi uses 33 -> 263).
_ROLL_START, _ROLL_END = 33, 263


class DetectorError(FaceappError):
    """The detector's model files are missing, corrupt, or its runtime is not installed."""


@dataclass(frozen=True)
class FaceBox:
    """One BlazeFace detection in image pixels.

    score     : float in [0, 1]
    center    : (2,) float   box centre (x, y)
    size      : (2,) float   box width, height
    keypoints : (6, 2) float right eye, left eye, nose tip, mouth, right ear, left ear
                            (the subject's sides)
    """

    score: float
    center: np.ndarray
    size: np.ndarray
    keypoints: np.ndarray


@dataclass(frozen=True)
class FaceLandmarks:
    """The Face Mesh result for one face, in image pixels.

    points    : (468, 3) float  x, y in image pixels; z relative depth in the same pixel
                                scale, smaller = nearer the camera, 0 near the face centre
    presence  : float in [0, 1] the landmark model's face-presence probability
    detection : float in [0, 1] the BlazeFace score of the box it started from
    roi       : (center (2,), size, rotation) the final crop region (pixels, pixels, radians)
    """

    points: np.ndarray
    presence: float
    detection: float
    roi: tuple

    @property
    def score(self) -> float:
        """Combined confidence of the face: detector score x landmark presence."""
        return float(self.detection * self.presence)


def detector_dir(resources: Path | None = None) -> Path:
    """The folder holding the detector's model files (``resources/detector``)."""
    from faceapp import resources_dir

    return Path(resources) if resources is not None else resources_dir() / "detector"


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ---------------------------------------------------------------------------- image warping
def warp_affine(image: np.ndarray, matrix: np.ndarray, size: int) -> np.ndarray:
    """Sample a ``size x size`` float32 image from ``image`` through an affine map (Pillow, bilinear).

    image  : (h, w, 3) uint8
    matrix : (2, 3) float  output pixel centre (col + 0.5, row + 0.5, 1) -> source (x, y)
             in continuous pixel coordinates (pixel centres at +0.5)
    returns: (size, size, 3) float32 in 0..255; outside the image is black (the renderings'
             background). Downscaling by more than 1.5x is prefiltered with a Gaussian
             against aliasing.
    """
    from PIL import Image, ImageFilter

    source = Image.fromarray(np.ascontiguousarray(image[..., :3], dtype=np.uint8))
    scale = float(np.sqrt(abs(np.linalg.det(matrix[:, :2]))))  # source pixels per output pixel
    if scale > 1.5:
        source = source.filter(ImageFilter.GaussianBlur(radius=0.5 * (scale - 1.0)))
    warped = source.transform((size, size), Image.Transform.AFFINE, data=tuple(np.asarray(matrix, float).ravel()),
                              resample=Image.Resampling.BILINEAR)
    return np.asarray(warped, dtype=np.float32)


def roi_matrix(center, size: float, rotation: float, out_size: int) -> np.ndarray:
    """(2, 3) float: crop pixel -> image pixel for a square region rotated by ``rotation``.

    The crop's x axis points along (cos r, sin r) in the image (y down), as in MediaPipe's
    ImageToTensor / LandmarkProjection calculators.
    """
    c, s = np.cos(rotation), np.sin(rotation)
    k = size / out_size
    center = np.asarray(center, dtype=np.float64)
    linear = np.array([[c, -s], [s, c]]) * k
    offset = center - linear @ np.array([out_size / 2.0, out_size / 2.0])
    return np.hstack([linear, offset[:, None]])


# ---------------------------------------------------------------------------- BlazeFace decoding
@lru_cache(maxsize=1)
def blazeface_anchors() -> np.ndarray:
    """(896, 2) float: anchor centres (normalised) of the short-range model.

    SSD anchors with strides 8, 16, 16, 16 on a 128 input (consecutive layers of one stride
    are merged), two anchors per cell per layer, fixed anchor size 1.
    """
    centres = []
    for stride, per_cell in ((8, 2), (16, 6)):
        cells = int(np.ceil(_DETECTOR_SIZE / stride))
        y, x = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
        grid = np.stack([(x.ravel() + 0.5) / cells, (y.ravel() + 0.5) / cells], axis=1)
        centres.append(np.repeat(grid, per_cell, axis=0))
    return np.concatenate(centres)


def decode_blazeface(regressors: np.ndarray, logits: np.ndarray, min_score: float = _MIN_DETECTION_SCORE):
    """Decode raw BlazeFace outputs into normalised boxes, sorted by score.

    regressors : (896, 16) float
    logits     : (896,) float
    returns    : scores (k,), boxes (k, 4) as (cx, cy, w, h), keypoints (k, 6, 2), all in [0, 1]
    """
    anchors = blazeface_anchors()
    from scipy.special import expit

    scores = expit(np.clip(logits, -100.0, 100.0))
    keep = np.flatnonzero(scores >= min_score)
    keep = keep[np.argsort(-scores[keep])]
    raw = regressors[keep] / _DETECTOR_SIZE
    boxes = raw[:, :4].copy()
    boxes[:, :2] += anchors[keep]
    keypoints = raw[:, 4:16].reshape(-1, 6, 2) + anchors[keep][:, None, :]
    return scores[keep], boxes, keypoints


def _iou(box, boxes) -> np.ndarray:
    lo = np.maximum(box[:2] - box[2:] / 2, boxes[:, :2] - boxes[:, 2:] / 2)
    hi = np.minimum(box[:2] + box[2:] / 2, boxes[:, :2] + boxes[:, 2:] / 2)
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=1)
    union = np.prod(box[2:]) + np.prod(boxes[:, 2:], axis=1) - inter
    return inter / np.maximum(union, 1e-12)


def weighted_nms(scores, boxes, keypoints, iou: float = _NMS_IOU):
    """MediaPipe's weighted non-maximum suppression (overlapping boxes averaged by score).

    Inputs sorted by decreasing score; returns a list of (score, box (4,), keypoints (6, 2)).
    """
    remaining = np.arange(len(scores))
    faces = []
    while remaining.size:
        top = remaining[0]
        overlap = _iou(boxes[top], boxes[remaining]) > iou
        group = remaining[overlap]
        weights = scores[group] / scores[group].sum()
        faces.append((float(scores[top]),
                      (weights[:, None] * boxes[group]).sum(axis=0),
                      (weights[:, None, None] * keypoints[group]).sum(axis=0)))
        remaining = remaining[~overlap]
    return faces


# ---------------------------------------------------------------------------- the runtime
class FaceLandmarker:
    """MediaPipe face detection + Face Mesh on LiteRT (``ai_edge_litert``), CPU only.

    One instance is not thread-safe across calls (it guards its interpreters with a lock);
    :func:`load_face_landmarker` caches one per process.
    """

    def __init__(self, model_dir: Path | None = None, num_threads: int = 1):
        folder = detector_dir(model_dir)
        paths = [folder / DETECTOR_MODEL, folder / LANDMARK_MODEL]
        for path in paths:
            if not path.is_file():
                raise DetectorError(f"detector model missing: {path} (run python -m faceapp.tools.fetch_detector)")
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError as error:  # pragma: no cover - a dependency of faceapp
            raise DetectorError(f"the LiteRT runtime is not installed (pip install ai-edge-litert): {error}") from None
        self._lock = threading.Lock()
        try:
            self._detector = Interpreter(model_path=str(paths[0]), num_threads=num_threads)
            self._landmarker = Interpreter(model_path=str(paths[1]), num_threads=num_threads)
            self._detector.allocate_tensors()
            self._landmarker.allocate_tensors()
        except (RuntimeError, ValueError) as error:
            raise DetectorError(f"cannot load the detector models in {folder}: {error}") from None
        self._det_in = self._detector.get_input_details()[0]["index"]
        det_out = {d["name"]: d["index"] for d in self._detector.get_output_details()}
        self._det_boxes, self._det_scores = det_out["regressors"], det_out["classificators"]
        self._lm_in = self._landmarker.get_input_details()[0]["index"]
        lm_out = sorted(self._landmarker.get_output_details(), key=lambda d: -int(np.prod(d["shape"])))
        self._lm_points, self._lm_presence = lm_out[0]["index"], lm_out[1]["index"]

    # -------------------------------------------------------------- stages
    def detect_faces(self, image: np.ndarray, min_score: float = _MIN_DETECTION_SCORE) -> list[FaceBox]:
        """BlazeFace on the whole image (letterboxed to 128 x 128); faces sorted by score.

        image : (h, w, 3) uint8 RGB
        """
        image = _check_image(image)
        h, w = image.shape[:2]
        side = float(max(h, w))
        # letterbox: the square of side `side` centred on the image
        matrix = roi_matrix((w / 2.0, h / 2.0), side, 0.0, _DETECTOR_SIZE)
        tensor = warp_affine(image, matrix, _DETECTOR_SIZE) / 127.5 - 1.0
        with self._lock:
            self._detector.set_tensor(self._det_in, tensor[None].astype(np.float32))
            self._detector.invoke()
            regressors = self._detector.get_tensor(self._det_boxes)[0]
            logits = self._detector.get_tensor(self._det_scores)[0, :, 0]
        scores, boxes, keypoints = decode_blazeface(regressors, logits, min_score)
        offset = np.array([w / 2.0 - side / 2.0, h / 2.0 - side / 2.0])
        faces = []
        for score, box, points in weighted_nms(scores, boxes, keypoints):
            faces.append(FaceBox(score=score, center=box[:2] * side + offset, size=box[2:] * side,
                                 keypoints=points * side + offset))
        return faces

    def mesh_points(self, image: np.ndarray, center, size: float, rotation: float):
        """Face Mesh on one rotated square region; returns ((468, 3) image-pixel points, presence)."""
        image = _check_image(image)
        matrix = roi_matrix(center, size, rotation, _LANDMARK_SIZE)
        tensor = warp_affine(image, matrix, _LANDMARK_SIZE) / 255.0
        with self._lock:
            self._landmarker.set_tensor(self._lm_in, tensor[None].astype(np.float32))
            self._landmarker.invoke()
            raw = self._landmarker.get_tensor(self._lm_points).reshape(N_MESH_POINTS, 3).astype(np.float64)
            logit = float(self._landmarker.get_tensor(self._lm_presence).ravel()[0])
        points = np.empty_like(raw)
        points[:, :2] = raw[:, :2] @ matrix[:, :2].T + matrix[:, 2]
        points[:, 2] = raw[:, 2] * (size / _LANDMARK_SIZE)
        from scipy.special import expit

        return points, float(expit(logit))

    # -------------------------------------------------------------- the whole graph
    def __call__(self, image: np.ndarray, min_score: float = _MIN_DETECTION_SCORE,
                 refine: bool = True) -> FaceLandmarks | None:
        """The most confident face of ``image`` with its 468 points, or None when none is found.

        image  : (h, w, 3) uint8 RGB
        refine : run Face Mesh a second time on the region its own points define (as
                 MediaPipe does from the second video frame on; steadier than the box)
        """
        faces = self.detect_faces(image, min_score)
        if not faces:
            return None
        best = None
        for face in faces[:3]:
            center, size, rotation = detection_roi(face)
            points, presence = self.mesh_points(image, center, size, rotation)
            if refine:
                center, size, rotation = landmarks_roi(points)
                points, presence = self.mesh_points(image, center, size, rotation)
            result = FaceLandmarks(points=points, presence=presence, detection=face.score,
                                   roi=(center, size, rotation))
            if best is None or result.score > best.score:
                best = result
        return best


def detection_roi(face: FaceBox):
    """(center (2,), size, rotation) of the Face Mesh crop for a BlazeFace box.

    Square on the box's longer side times 1.5, rotated so that the right-eye -> left-eye
    key points (image left -> right on an upright face) become horizontal.
    """
    eye_vector = face.keypoints[1] - face.keypoints[0]
    rotation = _normalise_angle(-np.arctan2(-eye_vector[1], eye_vector[0]))
    return np.asarray(face.center, dtype=np.float64), float(max(face.size) * _ROI_SCALE), float(rotation)


def landmarks_roi(points: np.ndarray):
    """(center, size, rotation) of the crop around 468 Face Mesh points (image pixels).

    MediaPipe's face_landmarks_to_roi: rotation from the outer eye corners, the axis-aligned
    bounding box of all points, square on its longer side times 1.5.
    """
    eye_vector = points[_ROLL_END, :2] - points[_ROLL_START, :2]
    rotation = _normalise_angle(-np.arctan2(-eye_vector[1], eye_vector[0]))
    lo, hi = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    return (lo + hi) / 2.0, float((hi - lo).max() * _ROI_SCALE), float(rotation)


def _normalise_angle(angle: float) -> float:
    return float(angle - 2.0 * np.pi * np.floor((angle + np.pi) / (2.0 * np.pi)))


def _check_image(image) -> np.ndarray:
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] < 3 or array.shape[0] < 8 or array.shape[1] < 8:
        raise ValueError(f"image must have shape (h, w, 3), got {array.shape}")
    return array[..., :3]


_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def load_face_landmarker(model_dir: Path | None = None) -> FaceLandmarker:
    """A process-wide cached :class:`FaceLandmarker` for the models in ``model_dir``."""
    key = str(detector_dir(model_dir))
    with _CACHE_LOCK:
        if key not in _CACHE:
            _CACHE[key] = FaceLandmarker(model_dir)
        return _CACHE[key]


# ---------------------------------------------------------------------------- the detector's topology
CANONICAL_MODEL = "canonical_face_model.obj"


@lru_cache(maxsize=4)
def _canonical(folder: str):
    from faceapp.io.obj import parse_obj

    path = Path(folder) / CANONICAL_MODEL
    try:
        mesh, _ = parse_obj(path.read_text())
    except (OSError, ValueError) as error:
        raise DetectorError(f"cannot read the detector's canonical face {path}: {error}") from None
    if mesh.n_vertices != N_MESH_POINTS:
        raise DetectorError(f"{path}: expected {N_MESH_POINTS} vertices, got {mesh.n_vertices}")
    return mesh


def load_canonical_face(model_dir: Path | None = None):
    """The Face Mesh model's canonical face (:class:`faceapp.core.mesh.Mesh`, 468 vertices, cm,
    Y up, +Z out of the face): vertex i is detector point i."""
    return _canonical(str(detector_dir(model_dir)))


LANDMARK_MAP = "landmark_map.json"


@dataclass(frozen=True, eq=False)
class LandmarkMap:
    """Each faceapp landmark as a weighted combination of detector points.

    names        : (44,) landmark names (the template's when it is known, else the map's own)
    multipie     : (44,) int   Multi-PIE 68-point number of each landmark
    ict_vertices : (44,) int   vertex of the landmark on the ICT neutral
    indices      : (44, k) int detector points (padded by repeating the last one)
    weights      : (44, k) float their weights (rows sum to 1; padding weighs 0)
    sources      : where the correspondences come from
    """

    names: tuple[str, ...]
    multipie: np.ndarray
    ict_vertices: np.ndarray
    indices: np.ndarray
    weights: np.ndarray
    sources: tuple[str, ...]

    def ordered_like(self, ict_vertices, names) -> "LandmarkMap":
        """The map reordered (and renamed) to a template's landmarks, matched by ICT vertex."""
        ict_vertices = np.asarray(ict_vertices, dtype=np.int64).ravel()
        lookup = {int(v): i for i, v in enumerate(self.ict_vertices)}
        missing = [int(v) for v in ict_vertices if int(v) not in lookup]
        if missing:
            raise DetectorError(f"the detector's landmark map has no entry for ICT vertices {missing}")
        order = np.array([lookup[int(v)] for v in ict_vertices])
        return LandmarkMap(tuple(names), self.multipie[order], self.ict_vertices[order],
                           self.indices[order], self.weights[order], self.sources)


def load_landmark_map(model_dir: Path | None = None) -> LandmarkMap:
    """Read ``landmark_map.json`` (detector points -> the 44 landmarks) and check it."""
    import json

    path = detector_dir(model_dir) / LANDMARK_MAP
    try:
        document = json.loads(path.read_text())
        entries = document["landmarks"]
        width = max(len(e["mediapipe"]) for e in entries)
        indices = np.zeros((len(entries), width), np.int64)
        weights = np.zeros((len(entries), width))
        for row, entry in enumerate(entries):
            idx = [int(i) for i in entry["mediapipe"]]
            w = [float(x) for x in entry["weights"]]
            if len(idx) != len(w) or not idx:
                raise ValueError(f"entry {row}: mediapipe and weights differ in length")
            indices[row, :len(idx)], indices[row, len(idx):] = idx, idx[-1]
            weights[row, :len(w)] = w
        names = tuple(str(e["name"]) for e in entries)
        multipie = np.array([int(e["multipie"]) for e in entries], np.int64)
        ict = np.array([int(e["ict_vertex"]) for e in entries], np.int64)
        sources = tuple(str(s) for s in document.get("sources", ()))
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DetectorError(f"cannot read the detector's landmark map {path}: {error}") from None
    if indices.min() < 0 or indices.max() >= N_MESH_POINTS:
        raise DetectorError(f"{path}: detector point index out of range [0, {N_MESH_POINTS})")
    if not np.allclose(weights.sum(axis=1), 1.0, atol=1e-4) or (weights < 0).any():
        raise DetectorError(f"{path}: every landmark's weights must be >= 0 and sum to 1")
    if len(set(names)) != len(names):
        raise DetectorError(f"{path}: duplicate landmark names")
    return LandmarkMap(names, multipie, ict, indices, weights, sources)
