"""Landmark sets and files, and atomic writes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from faceapp.core.landmarks import LandmarkSet
from faceapp.errors import LandmarkError
from faceapp.io.atomic import atomic_output, atomic_write_bytes, atomic_write_text
from faceapp.io.landmarks import read_landmarks, write_landmarks


def sample_set() -> LandmarkSet:
    return LandmarkSet(names=("nose_tip", "chin", "eye_outer_L"),
                       positions=[[0.0, 1.5, 10.25], [0.0, -8.0, 7.0], [4.5, 3.0, 6.0]],
                       confidence=[0.9, 0.5, 1.0], sources=("detector", "detector", "user"),
                       extras={"mesh": "face.obj", "units": "cm"})


def test_landmark_set_queries_and_edits():
    s = sample_set()
    assert s.missing(["chin", "mouth_corner_R", "nose_tip", "brow_inner_L"]) == ("mouth_corner_R", "brow_inner_L")
    np.testing.assert_array_equal(s.position("chin"), [0, -8, 7])
    np.testing.assert_array_equal(s.as_array(["eye_outer_L", "nose_tip"]), [[4.5, 3, 6], [0, 1.5, 10.25]])
    with pytest.raises(LandmarkError, match="2 landmark\\(s\\) missing: mouth_corner_R, brow_inner_L"):
        s.as_array(["chin", "mouth_corner_R", "brow_inner_L"])
    moved = s.with_position("chin", [1, 2, 3])
    np.testing.assert_array_equal(moved.position("chin"), [1, 2, 3])
    assert moved.sources[1] == "user" and moved.confidence[1] == 1.0
    np.testing.assert_array_equal(s.position("chin"), [0, -8, 7])  # the original is unchanged
    added = s.with_position("mouth_corner_R", [-3, -4, 8], confidence=0.7, source="detector")
    assert added.names[-1] == "mouth_corner_R" and added.confidence[-1] == 0.7
    removed = added.without("nose_tip")
    assert removed.names == ("chin", "eye_outer_L", "mouth_corner_R")
    assert removed.sources == ("detector", "user", "detector")
    assert removed.without("not there") is removed
    with pytest.raises(LandmarkError, match="duplicated"):
        LandmarkSet(names=("a", "a"), positions=np.zeros((2, 3)))
    with pytest.raises(LandmarkError, match="NaN"):
        LandmarkSet(names=("a",), positions=[[np.nan, 0, 0]])
    with pytest.raises(ValueError):
        s.with_position("a", [1, 2])


def test_landmark_file_round_trip_keeps_extras(tmp_path):
    s = sample_set()
    path = tmp_path / "face.landmarks.json"
    write_landmarks(path, s)
    document = json.loads(path.read_text())
    assert document["format"] == "faceapp-landmarks" and document["version"] == 1
    assert document["landmarks"][0] == {"name": "nose_tip", "position": [0.0, 1.5, 10.25],
                                        "confidence": 0.9, "source": "detector"}
    assert document["mesh"] == "face.obj"
    back = read_landmarks(path, known_names=["nose_tip", "chin", "eye_outer_L", "chin_extra"])
    assert back.names == s.names
    np.testing.assert_array_equal(back.positions, s.positions)
    np.testing.assert_array_equal(back.confidence, s.confidence)
    assert back.sources == s.sources
    assert back.extras == s.extras


def test_minimal_and_partial_files_from_other_tools(tmp_path):
    path = tmp_path / "partial.json"
    path.write_text(json.dumps({"format": "faceapp-landmarks", "version": 1, "tool": "my-script",
                                "landmarks": [{"name": "chin", "position": [1, 2, 3], "note": "by hand"}]}))
    s = read_landmarks(path)
    assert s.names == ("chin",) and s.confidence is None and s.sources is None
    write_landmarks(path, s)
    again = json.loads(path.read_text())
    assert again["tool"] == "my-script" and again["landmarks"][0]["note"] == "by hand"


BAD_FILES = {
    "not json": ("{not json", "corrupt landmark file (invalid JSON at line 1, column 2"),
    "not an object": ("[1, 2]", "JSON object"),
    "wrong format": ('{"format": "other", "version": 1, "landmarks": []}', "not a faceapp landmark file"),
    "wrong version": ('{"format": "faceapp-landmarks", "version": 2, "landmarks": []}', "version 2"),
    "no list": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": {}}', "must be a list"),
    "no name": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": [{"position": [0, 0, 0]}]}', "no name"),
    "two coordinates": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": '
                        '[{"name": "chin", "position": [0, 0]}]}', "3 numbers"),
    "string coordinate": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": '
                          '[{"name": "chin", "position": [0, "1", 0]}]}', "3 numbers"),
    "nan": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": '
            '[{"name": "chin", "position": [0, NaN, 0]}]}', "NaN"),
    "infinity": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": '
                 '[{"name": "chin", "position": [0, 1e999, 0]}]}', "NaN or infinite"),
    "duplicated": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": [{"name": "chin", "position": '
                   '[0, 0, 0]}, {"name": "chin", "position": [1, 0, 0]}]}', "duplicated landmark name(s): chin"),
    "unknown names": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": [{"name": "chin", "position": '
                      '[0, 0, 0]}, {"name": "tail", "position": [1, 0, 0]}, {"name": "wing", "position": [1, 0, 0]}]}',
                      "unknown landmark name(s): tail, wing"),
    "bad confidence": ('{"format": "faceapp-landmarks", "version": 1, "landmarks": '
                       '[{"name": "chin", "position": [0, 0, 0], "confidence": "high"}]}', "confidence"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_landmark_files(case, tmp_path):
    text, message = BAD_FILES[case]
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(LandmarkError) as info:
        read_landmarks(path, known_names=["chin", "nose_tip"])
    assert message in str(info.value) and "\n" not in str(info.value)


def test_missing_and_non_utf8_landmark_files(tmp_path):
    with pytest.raises(LandmarkError, match="no such file"):
        read_landmarks(tmp_path / "none.json")
    with pytest.raises(LandmarkError, match="folder"):
        read_landmarks(tmp_path)
    (tmp_path / "latin.json").write_bytes(b'{"format": "\xe9"}')
    with pytest.raises(LandmarkError, match="UTF-8"):
        read_landmarks(tmp_path / "latin.json")


def test_atomic_output_replaces_on_success_and_cleans_up_on_failure(tmp_path):
    path = tmp_path / "out.txt"
    atomic_write_text(path, "first")
    with pytest.raises(RuntimeError):
        with atomic_output(path) as temp:
            temp.write_text("half written")
            raise RuntimeError("writer crashed")
    assert path.read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    atomic_write_bytes(path, b"second")
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    fresh = tmp_path / "fresh.txt"
    atomic_write_text(fresh, "x")  # mkstemp's private 0600 is not left on the result
    mask = os.umask(0o022)
    os.umask(mask)
    assert fresh.stat().st_mode & 0o777 == 0o666 & ~mask
