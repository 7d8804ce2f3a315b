"""Texture through the movement map (the paper's checkerboard figure) and the deviation maps."""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.core.mapping import checkerboard, mesh_movement_map, sample_texture
from faceapp.core.mesh import Mesh
from faceapp.io.template import load_template
from transfer_cases import ict_neutral_mesh, template_uvs


def test_sample_texture_is_bilinear_with_v_up():
    image = np.zeros((2, 3, 1))
    image[1, :, 0] = [0.0, 1.0, 2.0]          # bottom row (v = 0)
    image[0, :, 0] = [10.0, 11.0, 12.0]       # top row (v = 1)
    uv = np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5], [0.25, 0.0], [np.nan, 0.2], [2.0, -1.0]])
    got = sample_texture(image, uv)[:, 0]
    assert np.allclose(got[:4], [0.0, 12.0, 6.0, 0.5])
    assert np.isnan(got[4]) and got[5] == pytest.approx(2.0)      # clamped
    assert sample_texture(image, [[1.25, 0.0]], wrap=True)[0, 0] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="uv"):
        sample_texture(image, np.zeros((3, 3)))


def test_checkerboard_carried_onto_a_target_of_another_topology(tmp_path):
    import imageio.v3 as iio

    from faceapp.io.render_maps import render_mesh

    level = load_template().dense
    head = ict_neutral_mesh()
    mapping = mesh_movement_map(head, level.neutral, level.triangles, opening_sides=level.opening_sides,
                                template_neutral=level.neutral)
    texture = checkerboard(256, 16)
    uv = mapping.carry(template_uvs(level))
    on = mapping.on_face
    colours = np.tile([0.75, 0.45, 0.35], (head.n_vertices, 1))      # off the face: no grey, no blue
    colours[on] = sample_texture(texture, uv[on])
    image = render_mesh(head, None, colours, focus=level.neutral, size=(256, 256))
    assert image.shape == (256, 256, 3)
    iio.imwrite(tmp_path / "checker.png", image)
    pixels = image.reshape(-1, 3).astype(float)
    light = ((pixels.min(axis=1) > 140) & (np.abs(pixels[:, 0] - pixels[:, 2]) < 30)).mean()
    dark = (pixels[:, 2] > pixels[:, 0] + 40).mean()           # the blue squares
    assert light > 0.05 and dark > 0.05, (light, dark)
    # a smile moves the board with the face
    smile = mapping.apply(np.asarray(level.deviation("mouthSmile_L"), dtype=np.float64))
    moved = render_mesh(head, head.vertices + smile, colours, focus=level.neutral, size=(256, 256))
    assert np.abs(moved.astype(int) - image.astype(int)).mean() > 0.5


def test_deviation_map_figure(tmp_path):
    from faceapp.io.render_maps import deviation_colors, write_deviation_maps

    level = load_template().dense
    source = Mesh.from_triangles(level.neutral, level.triangles)
    target = Mesh.from_triangles(level.neutral * 2.0, level.triangles)
    names = ["jawOpen", "eyeBlink_L"]
    deltas = np.stack([np.asarray(level.deviation(n), dtype=np.float64) for n in names])
    path = write_deviation_maps(tmp_path / "maps.png", names, source, deltas, target, 2 * deltas, size=160)
    import imageio.v3 as iio

    image = iio.imread(path)
    assert image.shape[:2] == (4 * 160, 2 * 160)
    # the colour maps: hot where the jaw moves, cold on the forehead
    colors = deviation_colors(np.linalg.norm(deltas[0], axis=1))
    chin = np.argmax(np.linalg.norm(deltas[0], axis=1))
    assert colors[chin, 0] > 0.8 and colors[chin, 2] < 0.2
    still = np.argmin(np.linalg.norm(deltas[0], axis=1))
    assert colors[still, 2] > 0.7
