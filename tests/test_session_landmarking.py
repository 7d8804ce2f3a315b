"""The landmarking document: placement order, undo/redo, mirror aid, errors."""

import numpy as np
import pytest

from faceapp.errors import LandmarkError
from faceapp.session.history import History
from faceapp.session.landmarking import LandmarkEditor, mirror_name

NAMES = ("eye_outer_R", "eye_outer_L", "mouth_corner_R", "mouth_corner_L", "nose_tip", "chin")


def test_place_advances_to_next_missing_and_emits():
    editor = LandmarkEditor(NAMES)
    seen = []
    editor.current_changed.connect(seen.append)
    editor.place([1, 2, 3])
    assert editor.position("eye_outer_R").tolist() == [1, 2, 3]
    assert editor.current == "eye_outer_L"
    editor.select("chin")
    editor.place([0, -5, 0])
    # after the last name the next missing wraps to the first missing one
    assert editor.current == "eye_outer_L"
    assert seen[:2] == ["eye_outer_L", "chin"]
    assert editor.missing() == ["eye_outer_L", "mouth_corner_R", "mouth_corner_L", "nose_tip"]


def test_undo_redo_restores_positions_and_current():
    editor = LandmarkEditor(NAMES)
    editor.place([1, 0, 0])
    editor.place([2, 0, 0])
    editor.move("eye_outer_R", [5, 5, 5])
    editor.undo()
    assert editor.position("eye_outer_R").tolist() == [1, 0, 0]
    editor.undo()
    assert editor.position("eye_outer_L") is None
    assert editor.current == "eye_outer_L"
    editor.redo()
    assert editor.position("eye_outer_L").tolist() == [2, 0, 0]
    editor.redo()
    assert editor.position("eye_outer_R").tolist() == [5, 5, 5]
    assert not editor.can_redo
    # a new edit after an undo drops the redo branch
    editor.undo()
    editor.remove("eye_outer_L")
    assert not editor.can_redo
    assert editor.current == "eye_outer_L"


def test_bad_edits_raise_specific_errors():
    editor = LandmarkEditor(NAMES)
    with pytest.raises(LandmarkError, match="unknown landmark"):
        editor.place([0, 0, 0], name="ear_L")
    with pytest.raises(LandmarkError, match="3 finite"):
        editor.place([0, np.nan, 0])
    with pytest.raises(LandmarkError, match="not placed"):
        editor.move("chin", [0, 0, 0])
    with pytest.raises(LandmarkError, match="unknown landmark name"):
        editor.set_all({"forehead": [0, 0, 0]})
    assert editor.placed() == []  # nothing changed by the failed edits
    assert not editor.can_undo


def test_mirror_proposal_from_symmetric_pairs():
    editor = LandmarkEditor(NAMES)
    # a face symmetric about the plane x = 2
    editor.set_all({"eye_outer_R": [-1, 3, 0], "eye_outer_L": [5, 3, 0],
                    "mouth_corner_R": [0, -2, 1], "nose_tip": [2, 0, 3]})
    proposal = editor.mirror_proposal("mouth_corner_L")
    assert mirror_name("mouth_corner_L") == "mouth_corner_R"
    assert proposal is None  # only one pair placed: no reliable plane
    editor.place([4, -2, 1], name="mouth_corner_L")
    editor.remove("eye_outer_L")
    editor.place([5, 3, 0], name="eye_outer_L")
    np.testing.assert_allclose(editor.mirror_proposal("eye_outer_L"), [5, 3, 0], atol=1e-12)
    np.testing.assert_allclose(editor.mirror_proposal("mouth_corner_R"), [0, -2, 1], atol=1e-12)
    assert editor.mirror_proposal("nose_tip") is None


def test_history_is_bounded():
    history = History(limit=3)
    for state in range(10):
        history.record(state)
    assert [history.undo(99), history.undo(98), history.undo(97)] == [9, 8, 7]
    assert not history.can_undo
