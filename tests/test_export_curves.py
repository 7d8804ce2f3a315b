"""AU curves as CSV and JSON: the values are the sampled curves, the parameters load back."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from faceapp.core.curves import AUCurve, Clip, MultiCurve
from faceapp.errors import ExportCancelled, ExportError
from faceapp.io.emotions import load_emotions, parse_emotions
from faceapp.io.export_curves import format_curves_csv, write_curves


@pytest.fixture(scope="module")
def clips():
    presets = load_emotions()
    presets["double"] = Clip("double", {"AU45": MultiCurve((AUCurve(0, 0.1, 0.2), AUCurve(0.4, 0.5, 0.7, 0.6)))},
                             fps=30, frames=24)
    return presets


def test_csv_holds_every_frame_of_every_curve(clips, tmp_path):
    written = write_curves(tmp_path / "curves", clips)
    assert sorted(p.name for p in written) == sorted([f"{n}.csv" for n in clips] + ["curves.json"])
    for name, clip in clips.items():
        with open(tmp_path / "curves" / f"{name}.csv", newline="") as stream:
            rows = list(csv.reader(stream))
        assert rows[0] == ["time", "frame", *clip.keys]
        table = np.array(rows[1:], dtype=float)
        times, weights = clip.sample()
        assert table.shape == (clip.frames, 2 + len(clip.keys))
        assert np.array_equal(table[:, 0], times)
        assert np.array_equal(table[:, 1], np.arange(1, clip.frames + 1))
        assert np.array_equal(table[:, 2:], weights)  # repr: exact


def test_json_holds_parameters_and_samples(clips, tmp_path):
    write_curves(tmp_path / "curves", clips, formats=("json",))
    document = json.loads((tmp_path / "curves" / "curves.json").read_text())
    assert document["schema"] == "faceapp-curves" and document["version"] == 1
    back = parse_emotions(document["emotion_set"])
    assert tuple(back) == tuple(clips)
    for name, clip in clips.items():
        times, weights = clip.sample()
        sample = document["samples"][name]
        assert sample["fps"] == clip.fps and sample["frames"] == list(range(1, clip.frames + 1))
        assert np.array_equal(sample["times"], times)
        for j, key in enumerate(clip.keys):
            assert np.array_equal(sample["weights"][key], weights[:, j])
        assert np.array_equal(back[name].sample()[1], weights)
    assert isinstance(back["double"].curves["AU45"], MultiCurve)


def test_curves_export_is_atomic(clips, tmp_path):
    folder = tmp_path / "curves"
    folder.mkdir()
    (folder / "happiness.csv").write_text("old\n")
    with pytest.raises(ExportCancelled):
        write_curves(folder, clips, cancel=lambda: True)
    assert [p.read_text() for p in folder.iterdir()] == ["old\n"]
    assert [p.name for p in tmp_path.iterdir()] == ["curves"]


def test_bad_requests(clips, tmp_path):
    with pytest.raises(ExportError, match="curve formats must be among csv, json"):
        write_curves(tmp_path / "c", clips, formats=("xlsx",))
    with pytest.raises(ExportError, match="no clips"):
        write_curves(tmp_path / "c", {})
    with pytest.raises(ExportError, match="CSV column"):
        format_curves_csv(Clip("x", {"AU1,AU2": AUCurve(0, 1, 2)}))
    with pytest.raises(ExportError, match="same file name"):
        write_curves(tmp_path / "c", {"a/b": clips["happiness"], "a_b": clips["anger"]})
