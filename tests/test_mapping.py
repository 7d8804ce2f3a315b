"""Movement mapping (faceapp.core.mapping) onto targets of other topologies.

The ICT head itself is the main target here: 26,719 vertices in quads, 56 separate parts
(face, eyeballs, teeth, gums, eyelashes...). The template lies exactly on the ICT neutral, so
with it as the conformed template the true deviation of every ICT vertex is the ICT shape's.
"""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.core.mapping import (LANDED_CLOSEST, LANDED_RAY, MappingOptions, closest_points_on_triangles,
                                  mesh_movement_map, movement_map, opening_regions, smoothstep_falloff)
from faceapp.core.mesh import Mesh
from faceapp.io.template import load_template
from transfer_cases import (ict_lip_sides, ict_narrow_face, ict_neutral_mesh, ict_positions, ict_vertex_uvs,
                            relative_errors, template_uvs)

EYEBALLS = slice(21451, 24591)
TEETH_AND_GUMS = slice(14062, 21451)
NARROW = 6706


@pytest.fixture(scope="module")
def level():
    return load_template().dense


@pytest.fixture(scope="module")
def ict_map(level):
    mesh = ict_neutral_mesh()
    face_size = float(np.linalg.norm(np.ptp(level.landmark_positions(), axis=0)))
    return mesh_movement_map(mesh, level.neutral, level.triangles, opening_sides=level.opening_sides,
                             face_size=face_size)


def _deviations(level, names):
    return np.stack([np.asarray(level.deviation(n), dtype=np.float64) for n in names])


def _ict_truth(names):
    neutral = ict_neutral_mesh().vertices
    return np.stack([ict_positions(n) - neutral for n in names])


def test_target_equal_to_the_template_maps_exactly_in_its_own_order(level):
    rng = np.random.default_rng(1)
    order = rng.permutation(level.n_vertices)
    inverse = np.argsort(order)
    target = Mesh.from_triangles(level.neutral[order], inverse[level.triangles])
    mapping = mesh_movement_map(target, level.neutral, level.triangles, opening_sides=level.opening_sides)
    deviations = _deviations(level, ["jawOpen", "eyeBlink_L", "mouthSmile_R"])
    out = mapping.apply(deviations)
    assert out.shape == (3, level.n_vertices, 3)
    assert np.abs(out - deviations[:, order]).max() <= 1e-9 * np.abs(deviations).max()
    assert (mapping.falloff == 1).all()
    single = mapping.apply(deviations[1].astype(np.float32), dtype=np.float32)     # what a big target gets
    assert single.dtype == np.float32 and single.shape == (level.n_vertices, 3)
    np.testing.assert_allclose(single, out[1], atol=1e-6 * np.abs(deviations).max())
    inner = np.setdiff1d(np.arange(level.n_vertices), level.boundary_vertices)
    assert mapping.on_face[inverse[inner]].mean() >= 0.999   # a crease vertex may disagree with every triangle


def test_ict_head_follows_the_face_and_keeps_separate_parts_still(level, ict_map):
    names = ["jawOpen", "mouthSmile_L", "eyeBlink_R", "browInnerUp_L", "cheekPuff_R"]
    out = ict_map.apply(_deviations(level, names))
    truth = _ict_truth(names)
    assert out.shape == (len(names), ict_neutral_mesh().n_vertices, 3)
    rel, _, p99 = relative_errors(out[:, :NARROW], truth[:, :NARROW])
    # what remains is the template's resolution (4.6k vertices carry ICT's 6.7k-vertex detail,
    # e.g. at the lid margins of a blink), not the mapping (exact for the template, see above)
    assert rel.mean() <= 0.04 and rel.max() <= 0.06, rel
    assert p99.max() <= 0.10, p99
    # eyeballs, teeth, gums and tongue do not move; the back of the head does not either
    assert np.abs(out[:, EYEBALLS]).max() == 0
    assert np.abs(out[:, TEETH_AND_GUMS]).max() == 0
    head = ict_neutral_mesh().vertices
    reach = (MappingOptions().max_distance + MappingOptions().blend_distance) * ict_map.face_size
    back = np.flatnonzero(head[:, 2] < head[:NARROW, 2].min() - reach)
    assert len(back) > 500 and np.abs(out[:, back]).max() == 0


def test_falloff_beyond_the_template_is_smooth_not_a_tear(level, ict_map):
    mesh = ict_neutral_mesh()
    jaw = ict_map.apply(_deviations(level, ["jawOpen"])[0])
    e = mesh.edges
    length = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    jump = np.linalg.norm(jaw[e[:, 0]] - jaw[e[:, 1]], axis=1)
    # the blend: edges off the face with a weight below 1 at one end at least
    outside = ~ict_map.on_face[e].any(axis=1) & (ict_map.falloff[e].max(axis=1) > 0) & (ict_map.falloff[e].min(axis=1) < 1)
    assert outside.sum() > 1000
    blend = MappingOptions().blend_distance * ict_map.face_size
    largest = np.linalg.norm(jaw, axis=1).max()
    # a smoothstep over the blend distance changes at most 1.5 * largest / blend per unit length;
    # allow the expression's own gradient on top. A hard cut would jump by ~largest in one edge.
    slope = jump[outside] / length[outside]
    assert slope.max() <= 4.0 * largest / blend, slope.max() * blend / largest
    # the weight really falls off: from 1 at the face to 0 within reach
    weights = ict_map.falloff[~ict_map.on_face & (ict_map.falloff > 0)]
    assert weights.min() < 0.2 and weights.max() > 0.8


def _side_errors(mapping, level, conformed, upper_ict, lower_ict):
    regions = opening_regions(conformed, level.triangles, level.opening_sides, MappingOptions().opening_zone)
    up_wrong = np.isin(mapping.triangles[upper_ict], regions["mouth_lower"]) & (mapping.falloff[upper_ict] > 0)
    low_wrong = np.isin(mapping.triangles[lower_ict], regions["mouth_upper"]) & (mapping.falloff[lower_ict] > 0)
    return int(up_wrong.sum()), int(low_wrong.sum())


@pytest.mark.slow
def test_no_vertex_lands_across_the_mouth_where_the_lips_touch(level):
    # ICT's lips touch; move the conformed template by 0.8% of the face size (a registration
    # error) so that plain closest points put contact vertices of one lip on the other
    # (within 3% of the face size of a mouth corner the lips are closer than such an error and
    # move alike: those vertices are left out)
    upper, lower = ict_lip_sides()
    mesh = ict_neutral_mesh()
    face_size = float(np.linalg.norm(np.ptp(level.landmark_positions(), axis=0)))
    corners = level.neutral[[level.opening_sides["mouth_upper"][0], level.opening_sides["mouth_upper"][-1]]]

    def away(ids):
        return ids[np.linalg.norm(mesh.vertices[ids][:, None] - corners[None], axis=2).min(axis=1) > 0.03 * face_size]

    upper, lower = away(upper), away(lower)
    for shift in ([0, -0.008, 0], [0, 0.008, 0], [0, 0, 0.006], [0.006, 0, 0]):
        conformed = level.neutral + np.asarray(shift) * face_size
        mapping = mesh_movement_map(mesh, conformed, level.triangles, opening_sides=level.opening_sides,
                                    face_size=face_size)
        assert _side_errors(mapping, level, conformed, upper, lower) == (0, 0), shift
        plain = mesh_movement_map(mesh, conformed, level.triangles, face_size=face_size)
        if shift[1] != 0:
            assert sum(_side_errors(plain, level, conformed, upper, lower)) > 0, "the case does not test anything"
    # and jawOpen moves the lower lip, not the upper one
    mapping = mesh_movement_map(mesh, level.neutral, level.triangles, opening_sides=level.opening_sides)
    jaw = np.linalg.norm(mapping.apply(_deviations(level, ["jawOpen"])[0]), axis=1)
    near_contact_up = upper[mesh.vertices[upper, 2] > 10.9]
    near_contact_low = lower[mesh.vertices[lower, 2] > 10.9]
    assert np.median(jaw[near_contact_low]) > 4 * np.median(jaw[near_contact_up])


def test_point_cloud_target_without_normals(level):
    # points sampled on the ICT face (not at its vertices), no normals: PCA normals, unsigned
    face = ict_narrow_face()
    rng = np.random.default_rng(3)
    tris = face.triangles[rng.integers(0, len(face.triangles), 8000)]
    r1, r2 = rng.random(8000), rng.random(8000)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.einsum("mk,mkd->md", bary, face.vertices[tris])
    names = ["jawOpen", "mouthSmile_L", "browInnerUp_R"]
    truth = np.einsum("mk,smkd->smd", bary, _ict_truth(names)[:, tris])
    mapping = mesh_movement_map(Mesh.points(points), level.neutral, level.triangles,
                                opening_sides=level.opening_sides)
    rel, _, _ = relative_errors(mapping.apply(_deviations(level, names)), truth)
    assert rel.max() <= 0.06, rel
    assert (mapping.landed == LANDED_RAY).mean() > 0.9


def test_inside_out_target_is_handled(level):
    mesh = ict_narrow_face()
    flipped = Mesh.from_triangles(mesh.vertices, mesh.triangles[:, ::-1])
    names = ["jawOpen", "eyeBlink_L"]
    normal = mesh_movement_map(Mesh.from_triangles(mesh.vertices, mesh.triangles), level.neutral, level.triangles,
                               opening_sides=level.opening_sides).apply(_deviations(level, names))
    inverted = mesh_movement_map(flipped, level.neutral, level.triangles,
                                 opening_sides=level.opening_sides).apply(_deviations(level, names))
    assert np.allclose(normal, inverted, atol=1e-9)


def test_colours_and_uvs_are_carried_by_the_same_weights(level, ict_map):
    uv_template = template_uvs(level)
    uv_ict = ict_vertex_uvs()
    carried = ict_map.carry(uv_template)
    check = np.flatnonzero(~np.isnan(uv_ict[:NARROW, 0]))
    assert len(check) > 5000
    error = np.abs(carried[check] - uv_ict[check]).max(axis=1)
    # exact up to the template's resolution: larger only inside the nostrils and the inner lips,
    # which the template does not reach
    assert np.median(error) <= 5e-4 and np.percentile(error, 95) <= 3e-3 and error.max() <= 0.05
    # a colour per template vertex comes back where the target sits on the template
    colours = np.column_stack([level.neutral[:, 1], level.neutral[:, 0], np.ones(level.n_vertices)])
    got = ict_map.carry(colours)
    ict = ict_neutral_mesh().vertices
    on = np.flatnonzero(ict_map.on_face[:NARROW])
    assert len(on) > 6000
    off = np.abs(got[on, 0] - ict[on, 1]) / ict_map.face_size
    assert np.median(off) <= 1e-3 and np.percentile(off, 99) <= 0.01
    far = ict_map.landed == 0
    assert far.any() and np.isnan(got[far]).all()


def test_closest_points_on_triangles_matches_trimesh():
    import trimesh

    rng = np.random.default_rng(5)
    corners = rng.normal(size=(2000, 3, 3))
    points = rng.normal(size=(2000, 3)) * 2
    mine, squared = closest_points_on_triangles(points, corners)
    reference = trimesh.triangles.closest_point(corners, points)
    assert np.allclose(mine, reference, atol=1e-9)
    assert np.allclose(squared, np.sum((reference - points) ** 2, axis=1), atol=1e-9)


def test_smoothstep_falloff_shape():
    d = np.array([0.0, 1.0, 1.5, 2.0, 5.0])
    w = smoothstep_falloff(d, 1.0, 1.0)
    assert np.allclose(w, [1, 1, 0.5, 0, 0])


def test_bad_input_is_refused(level):
    with pytest.raises(ValueError, match="max_distance"):
        MappingOptions(max_distance=0)
    with pytest.raises(ValueError, match="target_normals"):
        movement_map(np.zeros((3, 3)), level.neutral, level.triangles, target_normals=np.zeros((2, 3)))
    mapping = movement_map(level.neutral[:10], level.neutral, level.triangles)
    with pytest.raises(ValueError, match="deviations"):
        mapping.apply(np.zeros((2, 5, 3)))
    assert mapping.landed.tolist().count(LANDED_CLOSEST) + mapping.landed.tolist().count(LANDED_RAY) == 10


@pytest.mark.slow
def test_lips_and_lids_keep_their_side_through_a_real_registration(level):
    """The ICT head (lips touching right up to the corners, lids meeting at the canthi) fitted
    with landmarks placed 1% of the face size off, as a person places them: no vertex lands on
    the other lip or lid, except within 1% of the face size of a corner, where the lip or lid is
    thinner than the registration's error there; those move no worse than the correctly sided
    vertices beside them (measured: wrong-side vertices 0.3-0.9% from a corner)."""
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.core.transfer import prepare_transfer
    from faceapp.pipeline.register import run_registration
    from transfer_cases import ict_opening_sides

    template = load_template()
    mesh = ict_neutral_mesh()
    true = mesh.vertices[template.landmark_ict_vertices]
    face_size = float(np.linalg.norm(np.ptp(true, axis=0)))
    noise = np.random.default_rng(1).normal(0.0, 0.01 * face_size / np.sqrt(3.0), true.shape)
    result = run_registration(mesh, LandmarkSet(tuple(template.landmark_names), true + noise), None, template).result
    conformed = result.dense
    mapping = mesh_movement_map(mesh, conformed, level.triangles, opening_sides=level.opening_sides,
                                template_neutral=level.neutral, face_size=face_size)
    regions = opening_regions(conformed, level.triangles, level.opening_sides, MappingOptions().opening_zone)
    transfer = prepare_transfer("localmap", level.neutral, conformed, level.triangles, level.rim)
    for opening, shape in (("mouth", "jawOpen"), ("eye_L", "eyeBlink_L"), ("eye_R", "eyeBlink_R")):
        upper, lower, corners = ict_opening_sides(opening, level)
        wrong = np.concatenate([
            upper[np.isin(mapping.triangles[upper], regions[f"{opening}_lower"]) & (mapping.falloff[upper] > 0)],
            lower[np.isin(mapping.triangles[lower], regions[f"{opening}_upper"]) & (mapping.falloff[lower] > 0)]])
        from_corner = np.linalg.norm(mesh.vertices[wrong][:, None] - mesh.vertices[corners][None], axis=2).min(axis=1)
        assert (from_corner <= 0.01 * face_size).all(), (opening, from_corner / face_size)
        truth = ict_positions(shape) - mesh.vertices
        mapped = mapping.apply(transfer.apply(np.asarray(level.deviation(shape), dtype=np.float64)))
        error = np.linalg.norm(mapped - truth, axis=1) / np.linalg.norm(truth[:NARROW], axis=1).max()
        both = np.concatenate([upper, lower])
        near = both[np.linalg.norm(mesh.vertices[both][:, None] - mesh.vertices[corners][None], axis=2).min(axis=1)
                    <= 0.02 * face_size]
        if len(wrong):
            assert error[wrong].max() <= error[np.setdiff1d(near, wrong)].max(), opening


def test_a_vertex_whose_side_is_known_lands_nowhere_on_the_other_lip(level):
    """A cut rim's vertex has its lip fixed by the target's structure (``target_sides``). Where it
    lies on the other lip's surface (a fused scan's strip after a registration a row off), it is
    landed again anywhere but on that lip: not only off the other lip's half next to the loop,
    whose edge it would then land just beyond, still moving with the jaw."""
    target = Mesh.from_triangles(level.neutral, level.triangles)
    zone = MappingOptions().opening_zone
    near = opening_regions(level.neutral, level.triangles, level.opening_sides, zone, ratio=1.0)
    wide = opening_regions(level.neutral, level.triangles, level.opening_sides, 2 * zone, ratio=1.0)
    lower_lip = np.unique(level.triangles[near["mouth_lower"]])
    lower_lip = np.setdiff1d(lower_lip, np.unique(level.triangles[near["mouth_upper"]]))
    declared_upper = lower_lip[::3]
    mapping = mesh_movement_map(target, level.neutral, level.triangles, opening_sides=level.opening_sides,
                                target_sides={"mouth_upper": declared_upper})
    given = declared_upper[np.isin(declared_upper, mapping.sides["mouth_upper"])]
    assert len(given) >= 0.8 * len(declared_upper)
    assert not np.isin(mapping.triangles[given], wide["mouth_lower"]).any()


@pytest.mark.slow
def test_jaw_opening_moves_each_lip_alone_near_the_mouth_corners(level, template):
    # ICT's lips touch up to the corners, where the template's triangles run from one lip to the
    # other: a vertex landing there took a blend of both lips (jawOpen off by up to a third of its
    # largest displacement, two thirds with the fit 0.4% of the face size high). With the motion
    # of the shape that opens the mouth, each lip's vertices move with their own lip.
    from faceapp.pipeline.transfer import opening_motion

    mesh = ict_neutral_mesh()
    upper, lower = ict_lip_sides()
    lips = np.union1d(upper, lower)
    true = ict_positions("jawOpen") - mesh.vertices
    largest = float(np.linalg.norm(true, axis=1).max())
    jaw = _deviations(level, ["jawOpen"])[0]
    face_size = float(np.linalg.norm(np.ptp(level.landmark_positions(), axis=0)))
    for shift in ([0, 0, 0], [0, 0.004, 0], [0, 0, 0.004]):
        conformed = level.neutral + np.asarray(shift) * face_size
        worst = {}
        for label, motion in (("plain", None), ("motion", opening_motion(template))):
            mapping = mesh_movement_map(mesh, conformed, level.triangles, opening_sides=level.opening_sides,
                                        template_neutral=level.neutral, face_size=face_size, opening_motion=motion)
            worst[label] = float(np.linalg.norm(mapping.apply(jaw) - true, axis=1)[lips].max()) / largest
        assert worst["plain"] > 0.25, "the case does not test anything"
        assert worst["motion"] < 0.2, (shift, worst)


def test_a_blink_does_not_relabel_the_eyes(level, template):
    """Only the shape that opens an opening (jawOpen) labels its sides by motion: a blink brings
    the lids together, and at the eye's corners, where they meet, the plain split stays."""
    from faceapp.pipeline.transfer import opening_motion

    mesh = ict_neutral_mesh()
    motion = opening_motion(template)
    kwargs = dict(opening_sides=level.opening_sides, template_neutral=level.neutral)
    every = mesh_movement_map(mesh, level.neutral, level.triangles, opening_motion=motion, **kwargs)
    mouth = mesh_movement_map(mesh, level.neutral, level.triangles, opening_motion={"mouth": motion["mouth"]}, **kwargs)
    plain = mesh_movement_map(mesh, level.neutral, level.triangles, **kwargs)
    assert set(motion) == {"mouth", "eye_L", "eye_R"}
    assert (every.weights != mouth.weights).nnz == 0
    for eye in ("eye_L_upper", "eye_L_lower", "eye_R_upper", "eye_R_lower"):
        np.testing.assert_array_equal(every.sides[eye], plain.sides[eye])
    assert (every.weights != plain.weights).nnz > 0          # the mouth's corners did change
