"""The committed template resources are exactly what the build script makes from the shared data."""

from __future__ import annotations

import json

import numpy as np
import pytest

import faceapp
from faceapp.io.obj import parse_obj
from faceapp.tools import build_template

COMMITTED = faceapp.resources_dir() / "template"
DATA = faceapp.shared_data_dir() / "ict-facekit"


def assert_json_close(built, committed, where="") -> None:
    """Equal JSON documents, numbers equal to float32 precision."""
    if isinstance(committed, dict):
        assert isinstance(built, dict) and set(built) == set(committed), where
        for key in committed:
            assert_json_close(built[key], committed[key], f"{where}.{key}")
    elif isinstance(committed, list):
        assert isinstance(built, list) and len(built) == len(committed), where
        for i, (a, b) in enumerate(zip(built, committed)):
            assert_json_close(a, b, f"{where}[{i}]")
    elif isinstance(committed, float) and not isinstance(committed, bool):
        # statistics are rounded to 3 decimals: allow one unit of rounding
        assert built == pytest.approx(committed, rel=1e-5, abs=1.5e-3), where
    else:
        assert built == committed, where


@pytest.mark.slow
def test_rebuild_matches_committed_resources(tmp_path):
    result = build_template.build(DATA)
    build_template.write_resources(result, tmp_path, DATA)
    with np.load(tmp_path / "template.npz") as built, np.load(COMMITTED / "template.npz") as committed:
        assert set(built.files) == set(committed.files)
        for name in committed.files:
            a, b = built[name], committed[name]
            assert a.shape == b.shape and a.dtype == b.dtype, name
            if np.issubdtype(b.dtype, np.integer):
                assert np.array_equal(a, b), name
            else:
                assert np.allclose(a, b, rtol=1e-6, atol=1e-6), name
    for name in ("template.json", "landmarks.json", "aus.json"):
        assert_json_close(json.loads((tmp_path / name).read_text()), json.loads((COMMITTED / name).read_text()), name)
    assert (tmp_path / "LICENSE-ICT-FaceKit.txt").read_text() == (COMMITTED / "LICENSE-ICT-FaceKit.txt").read_text()
    assert (tmp_path / "README.md").read_text().split("| level")[0] == (COMMITTED / "README.md").read_text().split("| level")[0]
    assert (COMMITTED / "LICENSE-ICT-FaceKit.txt").read_text() == (DATA / "LICENSE").read_text()
    for name in ("neutral_coarse.obj", "neutral_dense.obj"):
        built_mesh, _ = parse_obj((tmp_path / name).read_text())
        committed_mesh, _ = parse_obj((COMMITTED / name).read_text())
        assert np.array_equal(built_mesh.triangles, committed_mesh.triangles), name
        assert np.allclose(built_mesh.vertices, committed_mesh.vertices, rtol=1e-7, atol=1e-7), name


def test_resources_stay_small():
    total = sum(p.stat().st_size for p in COMMITTED.iterdir())
    assert total < 10 * 1024 * 1024


def test_loop_ordering_helpers_on_a_small_mesh():
    """ordered_boundary_loops / loop_sides on a square ring (an annulus with one hole)."""
    # 4x4 grid of vertices with the centre cell removed: outer loop of 12, inner loop of 4
    xs, ys = np.meshgrid(np.arange(4.0), np.arange(4.0))
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(16)])
    triangles = []
    for j in range(3):
        for i in range(3):
            if (i, j) == (1, 1):
                continue
            a, b, c, d = j * 4 + i, j * 4 + i + 1, (j + 1) * 4 + i + 1, (j + 1) * 4 + i
            triangles += [[a, b, c], [a, c, d]]
    loops = build_template.ordered_boundary_loops(np.array(triangles))
    assert sorted(len(loop) for loop in loops) == [4, 12]
    inner = next(loop for loop in loops if len(loop) == 4)
    assert set(inner.tolist()) == {5, 6, 9, 10}
    # a hole runs clockwise seen from +Z (normals point to +Z)
    p = vertices[inner][:, :2]
    area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    assert area < 0
    upper, lower = build_template.loop_sides(vertices + np.array([[0.01 * k, 0.0, 0.0] for k in range(16)]), inner)
    assert vertices[upper[1:-1], 1].mean() >= vertices[lower[1:-1], 1].mean()


def test_head_rebuild_matches_the_committed_head_level():
    from faceapp.tools import build_head

    built = build_head.build(DATA)
    with np.load(COMMITTED / build_head.HEAD_FILE) as committed:
        assert set(built) == set(committed.files)
        for name in committed.files:
            a, b = np.asarray(built[name]), committed[name]
            assert a.shape == b.shape, name
            assert np.allclose(a, b, rtol=1e-9, atol=1e-12) if np.issubdtype(b.dtype, np.floating) \
                else np.array_equal(a, b), name
    loops = {name: built[name] for name in built if name == "rim" or name.startswith("opening_")}
    assert len(loops["rim"]) > max(len(v) for k, v in loops.items() if k != "rim")   # the neck cut
