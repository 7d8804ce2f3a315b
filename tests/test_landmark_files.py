"""The hand-checked landmark files of the shared targets (tests/data/landmarks/<folder>.json).

They are ground truth for the registration benchmarks and for the automatic proposal, so a
broken one must not slip in: every shared target has a file with all 44 template landmarks,
each lies on the target's surface, the set has the template's handedness (a proper rotation
fits it better than a reflection and every _L/_R landmark is on its side of the midline), and
the similarity-fit residual is that of a face (no swapped or wild points). The checks are
also run on deliberately broken copies, so they are known to fail when they should. The two
developer tools that made the files (landmark_sheet, pick_landmarks) are driven as a user
runs them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from faceapp.core.correspondence import SurfaceIndex
from faceapp.core.landmarks import LandmarkSet
from faceapp.core.rigid import similarity_from_points
from faceapp.io.landmarks import read_landmarks
from faceapp.io.meshes import load_mesh
from faceapp.io.template import load_template

LANDMARK_DIR = Path(__file__).resolve().parent / "data" / "landmarks"
TARGETS = ("brucewick", "demosthenes", "male-head", "mediapipe-canonical", "nefertiti", "old-man-max",
           "suzanne", "walt-head")
STYLISED = {"brucewick", "suzanne"}  # faces whose proportions are far from the template's
ON_SURFACE = 0.005          # landmark to surface, fraction of face size
# similarity-fit residual (template landmarks -> file landmarks), fractions of face size: (rms, max)
HUMAN_RESIDUAL = (0.045, 0.09)
STYLISED_RESIDUAL = (0.09, 0.16)
SHEET_LIMIT = 300 * 1024


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def template_points(template):
    return template.dense.landmark_positions()


def face_size(points) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def fit_residual(source, target) -> tuple[float, float, object]:
    """(rms, max) residual of the best similarity source -> target as fractions of the target's
    face size, and the fit."""
    fit = similarity_from_points(source, target)
    r = np.linalg.norm(fit.apply(source) - target, axis=1) / face_size(target)
    return float(np.sqrt(np.mean(r ** 2))), float(r.max()), fit


def handedness_problems(names, template_points, points) -> list[str]:
    """Why ``points`` (44, 3) do not have the template's handedness (empty: they do)."""
    problems = []
    mirror = template_points * np.array([-1.0, 1.0, 1.0])
    proper, _, fit = fit_residual(template_points, points)
    mirrored, _, _ = fit_residual(mirror, points)
    if not proper < 0.9 * mirrored:
        problems.append(f"a reflection fits as well as a rotation (rms {proper:.3f} vs {mirrored:.3f})")
    local = fit.inverse().apply(points)  # in the template's frame: the subject's left is +X
    margin = 0.01 * face_size(template_points)
    for name, x in zip(names, local[:, 0]):
        if name.endswith("_L") and not x > margin:
            problems.append(f"{name} is not on the subject's left (x = {x:.2f} in template cm)")
        if name.endswith("_R") and not x < -margin:
            problems.append(f"{name} is not on the subject's right (x = {x:.2f} in template cm)")
    return problems


def residual_problems(folder, template_points, points) -> list[str]:
    rms_limit, max_limit = STYLISED_RESIDUAL if folder in STYLISED else HUMAN_RESIDUAL
    rms, worst, _ = fit_residual(template_points, points)
    problems = []
    if rms > rms_limit:
        problems.append(f"similarity residual rms {rms:.3f} > {rms_limit}")
    if worst > max_limit:
        problems.append(f"similarity residual max {worst:.3f} > {max_limit}")
    return problems


def load(folder, template) -> LandmarkSet:
    return read_landmarks(LANDMARK_DIR / f"{folder}.json", known_names=template.landmark_names)


def test_every_shared_target_has_a_file(shared_data):
    folders = sorted(p.name for p in (shared_data / "targets").iterdir() if p.is_dir())
    assert tuple(folders) == TARGETS, "a shared target was added or removed: give it a landmark file"
    for folder in folders:
        assert (LANDMARK_DIR / f"{folder}.json").is_file(), folder
        sheet = LANDMARK_DIR / f"{folder}.png"
        assert sheet.is_file(), f"{folder}: the check sheet that was looked at is missing"
        assert sheet.stat().st_size <= SHEET_LIMIT, f"{folder}.png is larger than 300 KB"


@pytest.mark.parametrize("folder", TARGETS)
def test_file_is_complete_and_documented(folder, template):
    landmarks = load(folder, template)
    assert not landmarks.missing(template.landmark_names)
    assert len(landmarks) == 44
    extras = landmarks.extras
    assert extras.get("placed_by") == "hand-checked"
    assert len(extras.get("method", "")) > 40 and len(extras.get("notes", "")) > 20
    points = landmarks.as_array(template.landmark_names)
    gaps = np.linalg.norm(points[:, None] - points[None], axis=2) + np.eye(len(points)) * 1e9
    assert gaps.min() > 0.005 * face_size(points), "two landmarks (nearly) coincide"


@pytest.mark.parametrize("folder", TARGETS)
def test_landmarks_lie_on_the_surface(folder, template, target_file):
    mesh = load_mesh(target_file(folder)).mesh
    points = load(folder, template).as_array(template.landmark_names)
    distance = SurfaceIndex.from_mesh(mesh).closest(points).distances / face_size(points)
    worst = int(np.argmax(distance))
    assert distance[worst] <= ON_SURFACE, f"{template.landmark_names[worst]} is {distance[worst]:.4f} off the surface"


@pytest.mark.parametrize("folder", TARGETS)
def test_handedness_matches_the_template(folder, template, template_points):
    points = load(folder, template).as_array(template.landmark_names)
    assert handedness_problems(template.landmark_names, template_points, points) == []


@pytest.mark.parametrize("folder", TARGETS)
def test_similarity_residual_is_that_of_a_face(folder, template, template_points):
    points = load(folder, template).as_array(template.landmark_names)
    assert residual_problems(folder, template_points, points) == []


def swapped_names(names) -> list[str]:
    return [n[:-2] + ("_R" if n.endswith("_L") else "_L") if n.endswith(("_L", "_R")) else n for n in names]


@pytest.mark.parametrize("folder", ["male-head", "nefertiti", "brucewick", "suzanne"])
def test_the_checks_catch_broken_files(folder, template, template_points):
    names = template.landmark_names
    points = load(folder, template).as_array(names)
    # left and right swapped (a mirrored file): the handedness check fails
    lookup = {n: i for i, n in enumerate(names)}
    swapped = points[[lookup[n] for n in swapped_names(names)]]
    assert handedness_problems(names, template_points, swapped)
    # the whole set reflected through a plane: a reflection fits better than any rotation
    assert handedness_problems(names, template_points, points * np.array([1.0, -1.0, 1.0]))
    # two far-apart landmarks exchanged, or one thrown far off: the residual check fails
    exchanged = points.copy()
    a, b = lookup["eye_outer_R"], lookup["mouth_corner_L"]
    exchanged[[a, b]] = exchanged[[b, a]]
    assert residual_problems(folder, template_points, exchanged)
    wild = points.copy()
    wild[lookup["nose_tip"]] += 0.3 * face_size(points) * np.array([1.0, 0.0, 0.0])
    assert residual_problems(folder, template_points, wild)


# ---------------------------------------------------------------------------- the tools
def test_pick_landmarks_back_projects_pixel_picks(tmp_path, target_file, template):
    """Render a view, read a vertex's pixel off the saved camera and pick it: the landmark lands
    on that vertex (ray cast); ``name=@index`` puts it exactly there; the file stays valid."""
    from faceapp.tools.pick_landmarks import main, view_from_dict

    target = str(target_file("mediapipe-canonical"))
    out = tmp_path / "lm.json"
    picture = tmp_path / "view.png"
    assert main([target, "--out", str(out), "--view=+z/+y", "--zoom", "1.2", "--size", "400",
                 "--image", str(picture)]) == 0
    camera = picture.with_suffix(".camera.json")
    assert picture.stat().st_size > 10_000 and camera.is_file()
    view = view_from_dict(json.loads(camera.read_text()))
    mesh = load_mesh(target).mesh
    tip = mesh.vertices[4]  # MediaPipe's nose tip, in full view from the front
    px, py, _ = view.project(tip[None])[0]
    assert main([target, "--out", str(out), "--camera", str(camera), "--image", str(picture),
                 f"nose_tip={px:.3f},{py:.3f}", "chin=@175", "--meta", "placed_by=test"]) == 0
    landmarks = read_landmarks(out, known_names=template.landmark_names)
    assert landmarks.names == ("nose_tip", "chin")  # template order
    assert np.linalg.norm(landmarks.position("nose_tip") - tip) < 2 * view.pixel_size
    np.testing.assert_allclose(landmarks.position("chin"), mesh.vertices[175])
    assert landmarks.extras["placed_by"] == "test"
    # a pick that misses the target is refused and leaves the file as it was
    before = out.read_text()
    assert main([target, "--out", str(out), "--camera", str(camera), "--image", str(picture), "nose_base=2,2"]) == 1
    assert out.read_text() == before


def test_pick_on_a_point_cloud_takes_the_front_point_nearest_the_ray(target_file):
    from faceapp.core.landmark_detection import OrthoView
    from faceapp.core.mesh import Mesh
    from faceapp.tools.pick_landmarks import ray_hits

    mesh = load_mesh(target_file("mediapipe-canonical")).mesh
    cloud = Mesh(vertices=mesh.vertices)
    view = OrthoView.looking(mesh.vertices.mean(axis=0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 0.05, 400, 100.0)
    tip = mesh.vertices[4]
    hit = ray_hits(cloud, view, view.project(tip[None])[:, :2])[0]
    np.testing.assert_allclose(hit, tip)
    assert np.isnan(ray_hits(cloud, view, [[1.0, 1.0]])).all()


def test_landmark_sheet_renders_a_checkable_picture(tmp_path, target_file):
    from PIL import Image

    from faceapp.tools.landmark_sheet import main

    out = tmp_path / "sheet.png"
    assert main([str(target_file("mediapipe-canonical")), str(LANDMARK_DIR / "mediapipe-canonical.json"),
                 "--out", str(out), "--panel", "240"]) == 0
    image = np.asarray(Image.open(out).convert("RGB")).astype(float)
    assert image.shape == (2 * 240 + 18 * 12 + 30 + 26, 4 * 240, 3)
    assert out.stat().st_size <= SHEET_LIMIT
    panel = image[26:266, 240:480]  # the frontal view
    assert panel.std() > 20, "the frontal view is blank"
    # every landmark marker colour appears (the landmarks are drawn)
    from faceapp.tools.landmark_sheet import REGION_COLORS

    flat = image.reshape(-1, 3)
    for color in REGION_COLORS.values():
        assert (np.abs(flat - color).max(axis=1) < 30).sum() > 20, color


def test_landmark_sheet_draws_a_registration_over_the_target(tmp_path, template):
    """``--fit DIR`` draws the conformed template and the landmark residuals: here the target is
    the template's own coarse neutral, fitted by itself, with the template's landmarks."""
    from PIL import Image

    from faceapp.io.landmarks import write_landmarks
    from faceapp.io.meshes import save_mesh
    from faceapp.tools.landmark_sheet import load_fit_overlay, main

    coarse = template.coarse
    target = load_mesh(template.neutral_mesh_paths["coarse"]).mesh
    fit_dir = tmp_path / "fit"
    fit_dir.mkdir()
    save_mesh(target, fit_dir / "conformed_coarse.ply")
    overlay = load_fit_overlay(fit_dir)
    np.testing.assert_allclose(overlay.landmarks, coarse.landmark_positions(), atol=1e-6)
    lm = tmp_path / "lm.json"
    write_landmarks(lm, LandmarkSet(template.landmark_names, coarse.landmark_positions()))
    plain, fitted = tmp_path / "plain.png", tmp_path / "fitted.png"
    assert main([str(template.neutral_mesh_paths["coarse"]), str(lm), "--out", str(plain), "--panel", "200"]) == 0
    assert main([str(template.neutral_mesh_paths["coarse"]), str(lm), "--out", str(fitted), "--panel", "200",
                 "--fit", str(fit_dir)]) == 0

    def bluish(path):
        rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
        return int(((rgb[..., 2] - rgb[..., 0]) > 40).sum())

    assert bluish(fitted) > bluish(plain) + 2000
