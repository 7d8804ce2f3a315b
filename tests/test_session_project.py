"""The project document and its file: save/load round trip, errors, dirty tracking, autosave."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from faceapp.core.curves import AUCurve, Clip
from faceapp.core.nonrigid import RegistrationOptions, ScheduleStep
from faceapp.core.transfer_settings import TransferSettings
from faceapp.errors import ProjectError, ProjectTargetError
from faceapp.io.project import (PROJECT_VERSION, orphaned_recovery_files, read_project, recovery_path, sidecar_path,
                                target_reference)
from faceapp.session.project import FitResults, Project, discard_recovery, load_project, recovery_candidates

NAMES = ("eye_outer_R", "eye_outer_L", "nose_tip", "chin")


def clips():
    return {"smile": Clip("smile", {"AU12": AUCurve(0.1, 0.4, 1.0, 0.8, 0.6, 0.3)}),
            "brows": Clip("brows", {"AU1": AUCurve(0.0, 0.3, 0.9)}, fps=30, frames=40)}


@pytest.fixture
def target(tmp_path):
    path = tmp_path / "scans" / "face.obj"
    path.parent.mkdir()
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return path


def results(n=50, m=3):
    rng = np.random.default_rng(0)
    return FitResults(conformed=rng.normal(size=(n, 3)), conformed_coarse=rng.normal(size=(10, 3)),
                      template_errors=rng.random(n), covered=rng.random(n) > 0.1, face_size=12.5,
                      target_errors=rng.random(m), target_covered=np.ones(m, bool),
                      report={"registration": {"status": "ok"}})


def filled_project(target) -> Project:
    project = Project(NAMES, clips())
    project.set_target(target_reference(target))
    project.landmarks.place([1.0, 2.0, 3.0])
    project.landmarks.set_all({"eye_outer_R": [1.0, 2.0, 3.0], "nose_tip": [0.5, 0.25, 1.0]},
                              confidence={"nose_tip": 0.3})
    project.landmarks.place([4.0, 5.0, 6.0], name="chin")
    project.set_options(replace(RegistrationOptions(), dense=False, smoothness="membrane",
                                coarse_schedule=(ScheduleStep(10, 5, 3), ScheduleStep(1, 2, 4))))
    project.set_results(results())
    project.set_transfer_settings(TransferSettings(method="sumner", unfold=False, cut_openings=True))
    project.set_curve("smile", "AU6", AUCurve(0.2, 0.5, 1.1, 0.5, 0.2, 0.2))
    project.select("AU12")
    project.set_current_clip("brows")
    project.set_preview("AU12", 0.5)
    project.frame = 7
    return project


def test_round_trip_keeps_everything(tmp_path, target):
    project = filled_project(target)
    assert project.dirty
    (tmp_path / "work").mkdir()
    path = project.save(tmp_path / "work" / "job")  # the suffix is added
    assert path.name == "job.faceapp" and sidecar_path(path).is_file()
    assert not project.dirty
    document = json.loads(path.read_text())
    assert document["version"] == PROJECT_VERSION
    assert document["target"]["path"] == "../scans/face.obj"  # relative to the project file

    loaded = load_project(path, NAMES)
    assert not loaded.dirty and loaded.path == path
    assert loaded.target.path == target.resolve() and not loaded.target.changed()
    for name in NAMES:
        a, b = project.landmarks.position(name), loaded.landmarks.position(name)
        assert (a is None and b is None) or np.array_equal(a, b)
    assert loaded.landmarks.confidence("nose_tip") == pytest.approx(0.3)
    assert loaded.landmarks.confidence("chin") is None
    assert loaded.landmarks.current == project.landmarks.current == "eye_outer_L"
    assert loaded.options == project.options
    assert loaded.transfer_settings == TransferSettings(method="sumner", unfold=False, cut_openings=True)
    for name, array in project.results.arrays().items():
        np.testing.assert_array_equal(getattr(loaded.results, name), array)
    assert loaded.results.face_size == 12.5 and loaded.results.report == project.results.report
    assert set(loaded.clips) == {"smile", "brows"}
    assert loaded.clips["smile"].curves == project.clips["smile"].curves
    assert loaded.clips["brows"].fps == 30 and loaded.clips["brows"].frames == 40
    assert (loaded.selected, loaded.current_clip, loaded.frame, loaded.preview) == ("AU12", "brows", 7, {"AU12": 0.5})
    assert not loaded.landmarks.can_undo  # a loaded document starts a fresh history


def test_transfer_settings_drop_the_expressions_and_bad_saved_ones_warn(tmp_path, target):
    """A new transfer setting drops the expressions made with the old one (the window transfers
    again); a file without settings (older faceapp) opens with the defaults, and a bad or unknown
    entry opens with a warning naming it, the rest of the project intact."""
    project = filled_project(target)
    project.set_expressions(["AU12"], np.zeros((1, 3, 3), np.float32))
    seen = []
    project.changed.connect(seen.append)
    project.set_transfer_settings(project.transfer_settings)  # unchanged: nothing happens
    assert seen == [] and project.expression_deltas is not None
    project.set_transfer_settings(TransferSettings(method="copy"))
    assert project.expression_deltas is None and seen == ["expressions", "transfer"]
    with pytest.raises(ValueError, match="unknown transfer method 'magic'"):
        TransferSettings(method="magic")
    with pytest.raises(ValueError, match="cut_openings must be true or false"):
        TransferSettings(cut_openings="yes")

    path = project.save(tmp_path / "job.faceapp")
    document = json.loads(path.read_text())
    assert document["transfer"] == {"method": "copy", "unfold": True, "cut_openings": False}
    del document["transfer"]
    path.write_text(json.dumps(document))
    assert read_project(path).transfer == TransferSettings()
    document["transfer"] = {"method": "magic", "unfold": "no", "cut_openings": True, "speed": 3}
    path.write_text(json.dumps(document))
    data = read_project(path)
    assert data.transfer == TransferSettings(cut_openings=True)
    assert len(data.warnings) == 3
    assert any("transfer setting method: unknown transfer method 'magic'" in w for w in data.warnings)
    assert any("unknown transfer setting 'speed'" in w for w in data.warnings)
    assert data.landmarks.names  # the rest loads
    document["transfer"] = ["localmap"]
    path.write_text(json.dumps(document))
    with pytest.raises(ProjectError, match="'transfer' must be an object"):
        read_project(path)


def test_project_moves_with_its_target(tmp_path, target):
    project = filled_project(target)
    project.save(tmp_path / "job.faceapp")
    moved = tmp_path / "moved"
    moved.mkdir()
    os.rename(tmp_path / "job.faceapp", moved / "job.faceapp")
    os.rename(sidecar_path(tmp_path / "job.faceapp"), sidecar_path(moved / "job.faceapp"))
    os.rename(tmp_path / "scans", moved / "scans")
    # the relative path finds the target in its new place; the absolute one is gone
    document = json.loads((moved / "job.faceapp").read_text())
    document["target"]["path"] = "scans/face.obj"
    (moved / "job.faceapp").write_text(json.dumps(document))
    loaded = load_project(moved / "job.faceapp", NAMES)
    assert loaded.target.path == (moved / "scans" / "face.obj").resolve()
    assert loaded.results is not None


def test_missing_target_is_a_clear_error_and_can_be_located(tmp_path, target):
    project = filled_project(target)
    path = project.save(tmp_path / "job.faceapp")
    elsewhere = tmp_path / "face-copy.obj"
    elsewhere.write_bytes(target.read_bytes())
    target.unlink()
    with pytest.raises(ProjectTargetError, match="face.obj is missing"):
        load_project(path, NAMES)
    loaded = load_project(path, NAMES, target_path=elsewhere)  # same content: fit kept
    assert loaded.target.path == elsewhere.resolve() and loaded.results is not None and not loaded.warnings


def test_changed_target_keeps_landmarks_drops_the_fit(tmp_path, target):
    path = filled_project(target).save(tmp_path / "job.faceapp")
    target.write_text(target.read_text() + "v 2 2 2\n")
    loaded = load_project(path, NAMES)
    assert loaded.results is None
    assert any("changed since the project was saved" in w for w in loaded.warnings)
    assert loaded.landmarks.position("chin").tolist() == [4.0, 5.0, 6.0]


@pytest.mark.parametrize("mutate, message", [
    (lambda text: text[: len(text) // 2], "corrupt project file"),
    (lambda text: text.replace('"version": 1', '"version": 99'), "newer faceapp"),
    (lambda text: text.replace('"faceapp-project"', '"something-else"'), "not a faceapp project"),
    (lambda text: text.replace('"dense": false', '"dense": false, "stiffnes": 3'), None),
    (lambda text: text.replace('"smoothness": "membrane"', '"smoothness": "rubber"'), "smoothness must be one of"),
])
def test_bad_project_files(tmp_path, target, mutate, message):
    path = filled_project(target).save(tmp_path / "job.faceapp")
    path.write_text(mutate(path.read_text()))
    if message is None:  # an unknown option is a warning, not a failure
        assert any("stiffnes" in w for w in read_project(path).warnings)
        return
    with pytest.raises(ProjectError, match=message) as caught:
        load_project(path, NAMES)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_a_sidecar_of_another_save_is_dropped_with_a_warning(tmp_path, target):
    project = filled_project(target)
    path = project.save(tmp_path / "job.faceapp")
    old = sidecar_path(path).read_bytes()
    project.set_results(results(n=60))
    project.save()
    sidecar_path(path).write_bytes(old)  # as if the JSON save had been lost after the sidecar's
    loaded = load_project(path, NAMES)
    assert loaded.results is None and any("another save" in w for w in loaded.warnings)
    sidecar_path(path).write_bytes(b"garbage")
    loaded = load_project(path, NAMES)
    assert loaded.results is None and any("unreadable" in w for w in loaded.warnings)


def test_a_failed_save_leaves_the_old_file(tmp_path, target, monkeypatch):
    project = filled_project(target)
    path = project.save(tmp_path / "job.faceapp")
    before = path.read_bytes()
    project.landmarks.place([9.0, 9.0, 9.0])
    project.preview["AU12"] = float("nan")  # not JSON: the save must fail before touching the file
    with pytest.raises(ProjectError, match="cannot be saved"):
        project.save()
    assert path.read_bytes() == before and project.dirty
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.faceapp", "job.faceapp.npz", "scans"]


def test_dirty_and_autosave_revisions(tmp_path, target):
    project = Project(NAMES, clips())
    assert not project.dirty and not project.needs_autosave()
    project.select("AU12")
    project.set_preview("AU12", 0.3)
    assert not project.dirty, "view state is not an edit"
    project.landmarks.place([0.0, 0.0, 1.0])
    assert project.dirty and project.needs_autosave()
    recovery = project.write_recovery(tmp_path / "rec")
    assert recovery == recovery_path(tmp_path / "rec")
    assert project.dirty and not project.needs_autosave()
    project.landmarks.undo()
    assert project.needs_autosave()
    project.landmarks.redo()
    project.set_target(target_reference(target), keep_landmarks=True)
    project.save(tmp_path / "a.faceapp")
    assert not project.dirty and not project.needs_autosave()
    discard_recovery(tmp_path / "rec")
    assert not recovery.exists()


def test_clip_edits_undo_and_redo(target):
    project = Project(NAMES, clips())
    original = project.clips["smile"].curves["AU12"]
    edited = AUCurve(0.1, 0.5, 1.0, 0.4, 0.6, 0.3)
    project.set_curve("smile", "AU12", edited)
    assert project.clips["smile"].curves["AU12"] == edited and project.dirty
    project.undo_clips()
    assert project.clips["smile"].curves["AU12"] == original
    project.redo_clips()
    assert project.clips["smile"].curves["AU12"] == edited
    with pytest.raises(KeyError):
        project.set_curve("nope", "AU12", edited)


def test_autosave_recovery_after_a_crash(tmp_path, target):
    """A process that autosaved and died leaves a recovery file the next start finds."""
    import subprocess
    import sys

    folder = tmp_path / "recovery"
    script = (
        "import sys\n"
        "from faceapp.session.project import Project\n"
        "from faceapp.io.project import target_reference\n"
        f"p = Project({NAMES!r})\n"
        f"p.set_target(target_reference({str(target)!r}))\n"
        "p.landmarks.place([1.5, 2.5, 3.5])\n"
        f"p.write_recovery({str(folder)!r})\n"
        "import os; os._exit(3)\n")  # no clean exit: the recovery file stays
    assert subprocess.run([sys.executable, "-c", script]).returncode == 3
    found = recovery_candidates(folder)
    assert len(found) == 1 and found[0][1]["target"] == "face.obj" and found[0][1]["recovery_of"] is None
    recovered = load_project(found[0][0], NAMES)
    assert recovered.dirty and recovered.path is None
    assert recovered.landmarks.position("eye_outer_R").tolist() == [1.5, 2.5, 3.5]
    # this process's own autosave is never offered back to itself
    Project(NAMES).write_recovery(folder)
    assert orphaned_recovery_files(folder) == [found[0][0]]
