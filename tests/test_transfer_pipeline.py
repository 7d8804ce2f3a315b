"""The transfer stage of the pipeline: every shape and AU onto a target, quality, shapes export,
closed mouths cut open, and ``faceapp run`` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

import faceapp
from faceapp.core.mesh import Mesh
from faceapp.io.template import load_template
from faceapp.pipeline.transfer import cut_openings, fused_openings, transfer_to_target, write_shapes
from transfer_cases import ict_neutral_mesh, ict_positions, relative_errors


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def face_size(template):
    return float(np.linalg.norm(np.ptp(template.dense.landmark_positions(), axis=0)))


@pytest.fixture(scope="module")
def ict_result(template, face_size):
    # the ICT head itself, with its exact conformed template (the template lies on it)
    return transfer_to_target(ict_neutral_mesh(), template.dense.neutral, template, face_size=face_size)


def test_every_shape_and_au_reaches_the_target(template, ict_result):
    mesh = ict_neutral_mesh()
    assert ict_result.names[:55] == template.dense.shape_names
    assert len(ict_result.names) == 55 + len(template.aus)
    assert ict_result.target_deltas.shape == (len(ict_result.names), mesh.n_vertices, 3)
    # perfect correspondence: the mapped shapes are the ICT shapes on the face
    for name in ("jawOpen", "mouthSmile_L"):
        truth = ict_positions(name) - mesh.vertices
        rel = relative_errors(ict_result.delta(name)[None, :6706], truth[None, :6706])[0][0]
        assert rel < 0.06, (name, rel)
    # an AU is its weighted shapes (the default method is linear in the deviation), but around
    # the folds the unfolding opened in the AU or in its shapes (each is unfolded on its own)
    entry = template.au("AU12")
    combined = sum(w * ict_result.delta(s).astype(np.float64) for s, w in entry.shapes.items())
    differs = np.abs(ict_result.delta("AU12") - combined).max(axis=1) > 1e-4 * np.abs(combined).max()
    folds = ict_result.quality["folds_removed"]
    unfolded = set(folds["template"]["per_shape"]) | set(folds["target"]["per_shape"])
    if unfolded & ({"AU12"} | set(entry.shapes)):
        assert 0 < differs.mean() < 0.03                          # measured 1.5% of the head
    else:
        assert not differs.any()
    assert set(ict_result.timings_s) >= {"transfer", "mapping", "quality"}


def test_unfolding_keeps_still_parts_still(ict_result):
    """The ICT head's separate parts (eyeballs, teeth...) and the back of the head stay exactly
    still in every shape, after the unfolding as before it (it pins what the map keeps still)."""
    still = ict_result.movement.falloff == 0
    assert still.sum() > 1000
    assert ict_result.quality["folds_removed"]["target"]["triangles"] > 0
    assert not ict_result.target_deltas[:, still].any()


def test_quality_report_on_the_ict_head(template, ict_result):
    q = ict_result.quality
    json.dumps(q)                                                    # JSON-ready
    assert q["flipped_triangles_on"] == "target"
    # on the face, about as few flips as the ICT shapes themselves make on this mesh (jawOpen 52,
    # mouthSmile_L 8; most are at the inner lips); off the face the mouth socket follows the
    # nearest lip and folds (see the report of issue 4)
    flips = q["flipped_triangles"]["on_face_per_shape"]
    assert flips.get("jawOpen", 0) <= 60 and flips.get("mouthSmile_L", 0) <= 20 and flips.get("browInnerUp_L", 0) <= 2
    openings = q["openings"]
    for eye, blink in (("eye_L", "eyeBlink_L"), ("eye_R", "eyeBlink_R")):
        assert openings[eye]["open"]
        # the template's own blink leaves about 12% of the lid gap (its resolution at the lid
        # margin); the transfer must not add to that
        assert openings[eye][blink]["remaining"] <= 0.15
        assert not openings[eye]["fused"]
    mouth = openings["mouth"]
    assert mouth["jawOpen"]["gap"] > 0.05                             # fraction of face size
    assert mouth["jawOpen+mouthClose"]["remaining"] <= 0.25
    assert not mouth["fused"]                                          # ICT lips touch but are separate
    symmetry = q["asymmetry"]["aus"]
    assert symmetry["AU12"]["target"] == pytest.approx(symmetry["AU12"]["source"], abs=0.05)
    assert q["displacement_outside_face"]["max"] < 0.5


def test_shapes_are_written_in_the_targets_own_order(template, face_size, tmp_path):
    from faceapp.io.meshes import load_mesh

    level = template.dense
    rng = np.random.default_rng(2)
    order = rng.permutation(level.n_vertices)
    target = Mesh.from_triangles(level.neutral[order], np.argsort(order)[level.triangles])
    result = transfer_to_target(target, level.neutral, template, face_size=face_size, quality=False)
    paths = write_shapes(tmp_path, target, result)
    files = sorted(p.name for p in (tmp_path / "shapes").glob("*.ply"))
    assert len(files) == len(result.names)
    assert "mouthSmile_L.ply" in files and "AU12L.ply" in files and "AU12.ply" in files
    back = load_mesh(tmp_path / "shapes" / "jawOpen.ply").mesh
    expected = target.vertices + result.delta("jawOpen")
    assert back.n_vertices == target.n_vertices
    assert np.abs(back.vertices - expected).max() <= 1e-5 * np.abs(expected).max()
    assert paths


def test_transfer_methods_are_selectable(template, face_size):
    target = Mesh.from_triangles(template.dense.neutral, template.dense.triangles)
    deltas = {}
    for method in ("copy", "paper", "localmap", "sumner"):
        result = transfer_to_target(target, template.dense.neutral, template, face_size=face_size, method=method,
                                    aus=False, quality=False)
        assert result.method == method
        deltas[method] = result.delta("jawOpen")
    # a self-transfer: copy and localmap are exact, the gradient methods close
    jaw = np.asarray(template.dense.deviation("jawOpen"))
    assert np.abs(deltas["copy"] - jaw).max() < 1e-5
    assert np.abs(deltas["localmap"] - jaw).max() < 1e-4
    for method in ("paper", "sumner"):
        assert relative_errors(deltas[method][None], jaw[None])[0][0] < 0.3


@pytest.fixture(scope="module")
def male_head(template):
    """The shared male-head scan (fused lips and lids), registered with its checked landmarks."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.register import run_registration

    folder = faceapp.shared_data_dir() / "targets" / "male-head"
    mesh = load_mesh(folder / "face.obj").mesh
    landmarks = read_landmarks(faceapp.resources_dir().parent / "tests" / "data" / "landmarks" / "male-head.json",
                               known_names=template.landmark_names)
    result = run_registration(mesh, landmarks, None, template).result
    return mesh, result.dense, result.face_size


@pytest.mark.slow
def test_fused_mouth_of_a_scan_is_found_and_cut_open(template, male_head):
    from faceapp.pipeline.transfer import cut_target_openings

    mesh, conformed, size = male_head
    result = transfer_to_target(mesh, conformed, template, face_size=size, aus=False, quality=False)
    fused = fused_openings(mesh, result.movement, conformed, template, size)
    assert fused["mouth"][0] >= 10 and fused["mouth"][1] >= 0.8
    assert result.fused == fused and "mouth" in result.fused_opening_names     # without the quality report too
    opening = cut_target_openings(mesh, conformed, template, face_size=size, openings=("mouth",))
    cut, info = opening.mesh, opening.info
    assert (cut.n_vertices, info) == (cut_openings(mesh, conformed, template, face_size=size, openings=("mouth",))[0]
                                      .n_vertices, info)
    assert info["mouth"]["cut_vertices"] >= 10
    assert cut.n_faces == mesh.n_faces and cut.n_vertices > mesh.n_vertices
    assert np.array_equal(cut.vertices[:mesh.n_vertices], mesh.vertices)
    assert len(cut.boundary_edges) > len(mesh.boundary_edges) + 10       # a new boundary along the lip line
    opened = transfer_to_target(cut, conformed, template, face_size=size, aus=False, quality=False,
                                target_sides=opening.sides)
    after = fused_openings(cut, opened.movement, conformed, template, size)
    assert after["mouth"][1] < 0.5 and after["mouth"][0] < fused["mouth"][0] // 4
    assert "mouth" not in opened.fused_opening_names
    # with the lips apart, the unfolding opens the folds the shapes make on the scan (measured:
    # 1 of 436 left; fused, 339 of 947 stayed: jawOpen and its kin stretch the lips' joining triangles)
    fused_folds = result.quality["folds_removed"]["target"]
    folds = opened.quality["folds_removed"]["target"]
    assert folds["triangles"] > 100 and folds["remaining"] <= 0.02 * folds["triangles"]
    assert fused_folds["remaining"] > 5 * max(folds["remaining"], 1)
    # jawOpen now opens the mouth: each cut vertex and its copy part, one with each lip
    copies = np.arange(mesh.n_vertices, cut.n_vertices)
    originals = _originals(mesh, cut)
    jaw = opened.delta("jawOpen")
    parting = np.linalg.norm(jaw[copies] - jaw[originals], axis=1)
    largest = np.linalg.norm(jaw, axis=1).max()
    assert np.median(parting) > 0.3 * largest
    # every copy is on the lower lip and its original on the upper one (the cut's own sides)
    sides = opened.movement.sides
    assert np.isin(copies, sides["mouth_lower"]).all()
    assert np.isin(originals, sides["mouth_upper"]).all()
    # no polygon is stretched across the cut: no edge joins the two lips' vertices
    e = cut.edges
    label = np.zeros(cut.n_vertices, np.int8)
    label[sides["mouth_upper"]], label[sides["mouth_lower"]] = 1, 2
    joining = ((label[e[:, 0]] == 1) & (label[e[:, 1]] == 2)) | ((label[e[:, 0]] == 2) & (label[e[:, 1]] == 1))
    from faceapp.pipeline.transfer import _between_corners

    # (within CORNER_RADIUS of a corner the lips really meet and nothing is cut)
    middle = _between_corners(cut.vertices[e].mean(axis=1), conformed, template.dense, "mouth", 1.5 * size)
    assert not (joining & middle).any()
    # and no edge of either lip hangs across the opened mouth: near the corners the template's lip
    # triangles are about as near to either loop, and a vertex of the upper lip must not land on
    # one that moves with the jaw (measured before: 58 edges stretched 3x by jawOpen between the
    # corners, 45 by mouthFunnel; now 0-3 and 0-1 beyond twice the corner radius. Between 1.5 and
    # 2 corner radii the count moves between 9 and 19 with rounding-level changes of the fit:
    # there the lips really meet and ICT's own jawOpen stretches the skin up to 24x)
    away = _between_corners(cut.vertices[e].mean(axis=1), conformed, template.dense, "mouth", 2.0 * size)
    before = np.linalg.norm(cut.vertices[e[:, 0]] - cut.vertices[e[:, 1]], axis=1)
    for shape, most in (("jawOpen", 6), ("mouthFunnel", 3)):
        d = opened.delta(shape)
        after = np.linalg.norm(cut.vertices[e[:, 0]] + d[e[:, 0]] - cut.vertices[e[:, 1]] - d[e[:, 1]], axis=1)
        assert ((after > 3 * before) & away).sum() <= most, shape


@pytest.mark.slow
def test_cut_lips_of_the_demo_scan_open_without_strips(template):
    """The demo bust's lips are one coarse fused strip of triangles: the cut runs along a row of
    vertices (not in a zigzag through the strip), so jawOpen opens the mouth without triangles
    hanging across it (measured before: 18 edges stretched 3x or more, the strip's teeth)."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.demo import demo_landmarks_path, demo_target_path
    from faceapp.pipeline.register import run_registration
    from faceapp.pipeline.transfer import cut_target_openings

    mesh = load_mesh(demo_target_path()).mesh
    landmarks = read_landmarks(demo_landmarks_path(), known_names=template.landmark_names)
    result = run_registration(mesh, landmarks, None, template).result
    opening = cut_target_openings(mesh, result.dense, template, face_size=result.face_size)
    assert opening.info["mouth"]["cut_vertices"] >= 5
    transfer = transfer_to_target(opening.mesh, result.dense, template, face_size=result.face_size, aus=False,
                                  quality=False, target_sides=opening.sides)
    jaw = transfer.delta("jawOpen")
    cut = opening.mesh
    e = cut.edges
    before = np.linalg.norm(cut.vertices[e[:, 0]] - cut.vertices[e[:, 1]], axis=1)
    after = np.linalg.norm(cut.vertices[e[:, 0]] + jaw[e[:, 0]] - cut.vertices[e[:, 1]] - jaw[e[:, 1]], axis=1)
    assert (after > 3.0 * before).sum() <= 2
    # the mouth opens: the two rims of the cut part by a good share of the jaw's motion
    copies = np.arange(mesh.n_vertices, cut.n_vertices)
    originals = _originals(mesh, cut)
    mouth_copies = np.isin(copies, opening.sides["mouth_lower"])
    parting = np.linalg.norm(jaw[copies[mouth_copies]] - jaw[originals[mouth_copies]], axis=1)
    assert np.median(parting) > 0.3 * np.linalg.norm(jaw, axis=1).max()


def _originals(mesh, cut):
    """The original vertex of every copy (same position; the copies come after the originals)."""
    from scipy.spatial import cKDTree

    copies = cut.vertices[mesh.n_vertices:]
    _, index = cKDTree(mesh.vertices).query(copies)
    return index


def test_run_command_offers_the_transfer_methods():
    from faceapp.cli.commands import run
    from faceapp.core import transfer
    from faceapp.pipeline import job
    from faceapp.pipeline import transfer as pipeline_transfer

    assert run.METHODS == transfer.METHODS and run.DEFAULT_METHOD in transfer.METHODS
    assert run.EXPORTS == job.EXPORTS
    assert run.EXPRESSION_SCALES == pipeline_transfer.EXPRESSION_SCALES


@pytest.mark.slow
def test_faceapp_run_writes_shapes_and_the_report(tmp_path, template):
    from faceapp.cli.main import main

    target = faceapp.shared_data_dir() / "targets" / "mediapipe-canonical" / "canonical_face_model.obj"
    landmarks = faceapp.resources_dir().parent / "tests" / "data" / "landmarks" / "mediapipe-canonical.json"
    out = tmp_path / "run"
    code = main(["run", str(target), "--landmarks", str(landmarks), "--out", str(out), "--export", "shapes",
                 "--method", "copy"])
    assert code == 0
    files = sorted(p.stem for p in (out / "shapes").glob("*.ply"))
    assert set(files) == set(template.dense.shape_names) | {a.key for a in template.aus}
    report = json.loads((out / "report.json").read_text())
    assert report["transfer"]["method"] == "copy"
    assert report["transfer"]["shape_count"] == len(files)
    assert report["timings_s"]["transfer"] > 0 and report["timings_s"]["mapping"] > 0
    assert "openings" in report["quality"] and "flipped_triangles" in report["quality"]
    assert report["registration"]["status"] == "ok"


def test_blinks_close_eyes_more_open_than_the_source(template, face_size):
    # the left eye opened wider (its lids moved apart by a smooth local stretch): the source's
    # blink no longer reaches; the closure correction makes it close (the right eye needs less:
    # the template's own blink leaves about 12% there)
    level = template.dense
    v = np.asarray(level.neutral, dtype=np.float64)
    centre = v[np.asarray(level.openings["eye_L"])].mean(axis=0)
    weight = np.exp(-np.sum((v - centre) ** 2, axis=1) / (2 * 1.3 ** 2))
    wide = v.copy()
    wide[:, 1] += 0.45 * weight * (v[:, 1] - centre[1])
    target = Mesh.from_triangles(wide, level.triangles)
    plain = transfer_to_target(target, wide, template, face_size=face_size, close_lids=False)
    closed = transfer_to_target(target, wide, template, face_size=face_size)
    assert plain.quality["openings"]["eye_L"]["eyeBlink_L"]["remaining"] > 0.15
    assert closed.quality["openings"]["eye_L"]["eyeBlink_L"]["remaining"] <= 0.05
    assert closed.quality["lid_closure"]["eye_L"]["scale"] > 1.1
    assert closed.quality["lid_closure"]["eye_L"]["scale"] > closed.quality["lid_closure"]["eye_R"]["scale"]
    assert closed.quality["openings"]["eye_R"]["eyeBlink_R"]["remaining"] <= 0.05
    # the AUs of the blink follow; other shapes do not change
    assert np.abs(closed.delta("AU45L") - closed.delta("eyeBlink_L")).max() < 1e-5
    assert np.abs(closed.delta("jawOpen") - plain.delta("jawOpen")).max() == 0
    flips = closed.quality["flipped_triangles"]["on_face_per_shape"].get("eyeBlink_L", 0)
    assert flips <= plain.quality["flipped_triangles"]["on_face_per_shape"].get("eyeBlink_L", 0) + 5


def test_expression_scale_absolute_converts_units_only(template):
    """A face 10% smaller than the template, in millimetres: "face" shrinks the expressions with
    it, "absolute" keeps the source's size (only cm -> mm); units in any spelling."""
    from faceapp.errors import JobSettingsError
    from faceapp.pipeline.transfer import unit_length

    level = template.dense
    scaled = np.asarray(level.neutral) * 9.0                       # cm -> mm, and 10% smaller
    target = Mesh.from_triangles(scaled, level.triangles)
    size = float(np.linalg.norm(np.ptp(level.landmark_positions(), axis=0))) * 9.0
    jaw = np.asarray(level.deviation("jawOpen"), dtype=np.float64)
    common = dict(face_size=size, method="copy", aus=False, quality=False, close_lids=False)
    face = transfer_to_target(target, scaled, template, **common)
    assert np.abs(face.delta("jawOpen") - 9.0 * jaw).max() <= 1e-4 * 9.0 * np.abs(jaw).max()
    for units in ("mm", "MM", 0.001, "0.001"):
        absolute = transfer_to_target(target, scaled, template, expression_scale="absolute", units=units, **common)
        assert np.abs(absolute.delta("jawOpen") - 10.0 * jaw).max() <= 1e-4 * 10.0 * np.abs(jaw).max()
        assert absolute.report()["expression_scale"]["factor"] == pytest.approx(10.0)
        assert absolute.report()["expression_scale"]["face_scale"] == pytest.approx(9.0)
    assert unit_length("in") == 0.0254 and unit_length("cm") == 0.01
    for bad in ("furlong", "-1", 0, None, "nan"):
        with pytest.raises(JobSettingsError):
            unit_length(bad)
    with pytest.raises(JobSettingsError, match="units"):
        transfer_to_target(target, scaled, template, expression_scale="absolute", **common)


def test_each_opening_is_told_by_the_shape_that_moves_one_of_its_sides(template):
    """``opening_motion``: jawOpen for the mouth (its lower lip moves), for each eye the blink that
    closes it (its upper lid moves); the mapping's ``_moving_like`` then labels the template's
    triangles near each loop by that motion: beside the middle of a loop, that loop's side."""
    from faceapp.core.mapping import _moving_like, opening_regions
    from faceapp.pipeline.transfer import opening_motion

    lvl = template.dense
    motion = opening_motion(template)
    assert set(motion) == {"mouth", "eye_L", "eye_R"}
    names = list(lvl.shape_names)
    assert np.array_equal(motion["mouth"], np.asarray(lvl.deviations[names.index("jawOpen")]))
    for eye in ("eye_L", "eye_R"):
        up, low = (np.asarray(lvl.opening_sides[f"{eye}_{side}"]) for side in ("upper", "lower"))
        moved = np.linalg.norm(motion[eye], axis=1)
        assert moved[up].mean() > 3 * moved[low].mean()
    assert not np.array_equal(motion["eye_L"], motion["eye_R"])
    wide = opening_regions(lvl.neutral, lvl.triangles, lvl.opening_sides, 1.0, ratio=1.0)
    moving = _moving_like(np.asarray(lvl.neutral), np.asarray(lvl.triangles), lvl.opening_sides, wide, motion)
    for opening in ("mouth", "eye_L", "eye_R"):
        for side in ("upper", "lower"):
            loop = np.asarray(lvl.opening_sides[f"{opening}_{side}"])
            middle = loop[len(loop) // 2]
            beside = np.flatnonzero((np.asarray(lvl.triangles) == middle).any(axis=1))
            beside = beside[np.isin(beside, wide[f"{opening}_{side}"])]
            assert len(beside) and np.isin(beside, moving[f"{opening}_{side}"]).all(), (opening, side)


@pytest.mark.slow
def test_a_scan_with_seams_is_cut_open_like_the_scan_without(template, male_head):
    """The male-head scan split along seams down its midline and across its mouth (as a glTF
    exporter writes it): its fused mouth is cut open, the cut's two rims part under jawOpen, and
    the two copies of every seam vertex move alike in every shape."""
    from faceapp.pipeline.transfer import transfer_to_opened_target
    from transfer_cases import quadrant_islands, with_seams

    mesh, conformed, size = male_head
    mouth = template_point(template, conformed, "lip_upper_mid")
    seamed, original = with_seams(mesh, quadrant_islands(mesh, mouth))
    assert seamed.n_components == 4
    result, opened = transfer_to_opened_target(seamed, conformed, template, face_size=size, cut_openings=True,
                                               aus=False, quality=False)
    assert opened.info["mouth"]["cut_vertices"] >= 10
    n = seamed.n_vertices
    jaw = result.delta("jawOpen")
    parting = np.linalg.norm(jaw[n:] - jaw[opened.copied_from], axis=1)
    assert np.median(parting) > 0.3 * np.linalg.norm(jaw, axis=1).max()
    groups = [np.flatnonzero(original == v) for v in np.unique(original[np.bincount(original)[original] > 1])]
    seam_gap = max(float(np.ptp(result.target_deltas[:, g], axis=1).max()) for g in groups)
    assert seam_gap <= 1e-6 * size


def template_point(template, conformed, name: str) -> np.ndarray:
    """(3,) float: a template landmark on the conformed dense template."""
    level = template.dense
    k = list(template.landmark_names).index(name)
    corners = level.triangles[level.landmark_triangles[k]]
    return np.asarray(level.landmark_barycentric[k]) @ np.asarray(conformed)[corners]
