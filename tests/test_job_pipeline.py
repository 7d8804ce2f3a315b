"""The whole job (faceapp.pipeline.job) driven as a user drives it: ``faceapp run`` end to end
with every export, cancellation at every stage, bad input, settings, the GUI's reuse of results."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pygltflib
import pytest

import faceapp
from faceapp.errors import Cancelled, JobSettingsError, LandmarkError, MeshLoadError
from faceapp.io.export_video import read_video_properties
from faceapp.io.template import load_template
from faceapp.pipeline.job import STAGES, JobSettings, run_job
from tools.gltf_validator import assert_valid_gltf

CANONICAL = ("mediapipe-canonical", "canonical_face_model.obj")


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def canonical():
    """The sparse MediaPipe face (468 vertices: the fastest real target) and its landmark file."""
    target = faceapp.shared_data_dir() / "targets" / CANONICAL[0] / CANONICAL[1]
    landmarks = faceapp.resources_dir().parent / "tests" / "data" / "landmarks" / f"{CANONICAL[0]}.json"
    return target, landmarks


@pytest.fixture(scope="module")
def fitted(canonical, template, tmp_path_factory):
    """One finished job on the canonical face (shapes only), to reuse its results."""
    target, landmarks = canonical
    settings = JobSettings(target=target, landmarks=landmarks, out_dir=tmp_path_factory.mktemp("fitted") / "out")
    return run_job(settings, template=template)


def faceapp_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "faceapp", *args], capture_output=True, text=True, timeout=timeout)


def snapshot(folder):
    """Every path under ``folder`` (hidden ones too) with its bytes."""
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


@pytest.mark.slow
def test_faceapp_run_writes_every_export_with_exact_frame_counts(canonical, template, tmp_path):
    target, landmarks = canonical
    out = tmp_path / "run out"
    result = faceapp_cli("run", str(target), "--landmarks", str(landmarks), "--out", str(out),
                         "--export", "glb,frames,video,curves,shapes", "--emotions", "happiness,anger",
                         "--fps", "12", "--frames", "9", "--mode", "indirect")
    assert result.returncode == 0, result.stderr
    assert str(out) in result.stdout and "registration ok" in result.stdout
    assert sorted(p.name for p in out.iterdir()) == ["curves", "face.glb", "frames", "registration", "report.json",
                                                     "shapes", "video"]
    report = json.loads((out / "report.json").read_text())
    assert (report["format"], report["version"]) == ("faceapp-job-report", 1)
    assert [s["name"] for s in report["stages"]] == list(STAGES)
    assert all(s["status"] == "done" and s["seconds"] >= 0 for s in report["stages"])
    assert report["settings"]["exports"] == ["glb", "frames", "video", "curves", "shapes"]
    assert report["registration"]["status"] == "ok"
    assert report["transfer"]["shape_count"] == 55 + len(template.aus)
    assert report["transfer"]["expression_scale"]["scale"] == "face"
    assert {"transfer", "mapping", "quality", "export", "total"} <= set(report["timings_s"])
    assert report["export"]["clips"] == {"happiness": {"frames": 9, "fps": 12.0}, "anger": {"frames": 9, "fps": 12.0}}
    for name, paths in report["outputs"].items():
        for path in [paths] if isinstance(paths, str) else paths:
            assert (out / path).exists(), (name, path)
    # shapes: every source shape and AU, the target's own vertex order
    shapes = sorted(p.stem for p in (out / "shapes").glob("*.ply"))
    assert set(shapes) == set(template.dense.shape_names) | {a.key for a in template.aus}
    # glb: valid, one morph target per shape and AU, two animations of 9 keyframes
    assert_valid_gltf(out / "face.glb")
    gltf = pygltflib.GLTF2().load(str(out / "face.glb"))
    assert len(gltf.meshes[0].extras["targetNames"]) == len(shapes)
    assert [a.name for a in gltf.animations] == ["happiness", "anger"]
    assert all(gltf.accessors[a.samplers[0].input].count == 9 for a in gltf.animations)
    for clip in ("happiness", "anger"):
        frames = sorted((out / "frames" / clip).glob("frame_*"))
        assert len([f for f in frames if f.suffix == ".obj"]) == 9 and len([f for f in frames if f.suffix == ".ply"]) == 9
        assert read_video_properties(out / "video" / f"{clip}.mp4") == (9, 12.0)
        with open(out / "curves" / f"{clip}.csv", newline="") as handle:
            rows = list(csv.reader(handle))
        assert len(rows) == 1 + 9
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]      # no staging left
    assert (out / "registration" / "conformed.ply").is_file()


@pytest.mark.parametrize("where", ["load", "landmarks", "register", "register-iteration", "transfer", "export",
                                   "export-inside"])
def test_cancel_leaves_the_out_folder_untouched(canonical, template, fitted, tmp_path, where):
    target, landmarks = canonical
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier result")
    (out / "shapes").mkdir()
    (out / "shapes" / "old.ply").write_text("old")
    before = snapshot(out)
    state = {"cancel": False, "events": []}

    def progress(event):
        state["events"].append(event)
        stage = where.split("-")[0]
        if event.stage != stage:
            return
        if where == "register-iteration":
            state["cancel"] = event.step is not None and event.step.iteration >= 2
        elif where == "export-inside":
            state["cancel"] = event.fraction > 0.85 and "starting" not in event.message
        else:
            state["cancel"] = True

    # the long stages before the cancelled one are reused from an earlier job (fast), except
    # when the registration itself is the one cancelled
    reuse = {} if where.startswith("register") else {"registration": fitted.registration}
    settings = JobSettings(target=target, landmarks=landmarks, out_dir=out, exports=("shapes", "glb", "curves"),
                           emotions="happiness")
    with pytest.raises(Cancelled):
        run_job(settings, progress=progress, cancel=lambda: state["cancel"], template=template, **reuse)
    assert snapshot(out) == before
    assert state["events"][-1].stage == where.split("-")[0]
    # a folder that did not exist is not created
    fresh = tmp_path / "fresh"
    state["cancel"] = False
    with pytest.raises(Cancelled):
        run_job(JobSettings(target=target, landmarks=landmarks, out_dir=fresh), progress=progress,
                cancel=lambda: state["cancel"], template=template, **reuse)
    assert not fresh.exists()


def test_a_target_too_big_for_this_machine_is_refused_before_mapping(canonical, template, fitted, tmp_path,
                                                                     monkeypatch):
    """Every shape on every vertex of a multi-million-vertex scan can exceed the machine's memory:
    the job says so before allocating (it was killed by the system), and the out folder is untouched."""
    import faceapp.pipeline.transfer as transfer_stage
    from faceapp.errors import OutOfMemoryError

    target, landmarks = canonical
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier result")
    before = snapshot(out)
    monkeypatch.setattr(transfer_stage, "JOB_BYTES_PER_VERTEX_SHAPE", 10 ** 12)   # as if 468 vertices were 40 billion
    settings = JobSettings(target=target, landmarks=landmarks, out_dir=out, exports=("shapes",))
    with pytest.raises(OutOfMemoryError, match=r"shapes and AUs on 468 target vertices would need about .* of "
                                               r"memory, only .* is available; decimate the target"):
        run_job(settings, template=template, registration=fitted.registration)
    assert snapshot(out) == before


def test_bad_target_or_landmark_file_exits_1_with_one_line(canonical, tmp_path):
    target, landmarks = canonical
    bad_mesh = tmp_path / "bad.obj"
    bad_mesh.write_text("v 0 0 0\nf 1 2 3\n")
    bad_landmarks = tmp_path / "bad.json"
    bad_landmarks.write_text("{not json")
    few = tmp_path / "few.json"
    document = json.loads(landmarks.read_text())
    document["landmarks"] = document["landmarks"][:10]
    few.write_text(json.dumps(document))
    cases = [(bad_mesh, landmarks, "bad.obj"), (tmp_path / "missing.obj", landmarks, "missing.obj"),
             (target, bad_landmarks, "bad.json"), (target, tmp_path / "none.json", "none.json"),
             (target, few, "missing")]
    for mesh, lm, mentioned in cases:
        out = tmp_path / "out"
        result = faceapp_cli("run", str(mesh), "--landmarks", str(lm), "--out", str(out), "--export", "shapes")
        assert result.returncode == 1, (mesh, lm, result.stderr)
        lines = result.stderr.strip().splitlines()
        errors = [line for line in lines if line.startswith("faceapp: error:")]
        assert len(errors) == 1 and lines[-1] == errors[0] and mentioned in errors[0], result.stderr
        assert not [line for line in lines if "Traceback" in line]
        assert not out.exists()


def test_bad_settings_are_refused_before_any_work(canonical, tmp_path):
    target, landmarks = canonical
    for bad in ({"exports": ("shapes", "fbx")}, {"exports": ()}, {"method": "magic"}, {"mode": "sideways"},
                {"expression_scale": "absolute"}, {"expression_scale": "absolute", "units": "furlong"},
                {"units": -2}, {"fps": 0}, {"frames": 0}, {"frames": 2.5}, {"expression_scale": "huge"}):
        with pytest.raises(JobSettingsError):
            JobSettings(target=target, landmarks=landmarks, out_dir=tmp_path / "x", **bad)
    ok = JobSettings(target=target, landmarks=landmarks, out_dir=tmp_path / "x", exports="glb, shapes",
                     expression_scale="absolute", units="0.001", emotions="happiness, anger")
    assert ok.exports == ("glb", "shapes") and ok.emotions == ("happiness", "anger")
    assert JobSettings(target=target, emotions="all").emotions == "all"
    json.dumps(ok.to_json())
    # an unknown emotion fails in the load stage, before the registration; nothing is written
    with pytest.raises(faceapp.errors.EmotionSetError, match="joy"):
        run_job(JobSettings(target=target, landmarks=landmarks, out_dir=tmp_path / "e", exports=("glb",),
                            emotions="joy"))
    assert not (tmp_path / "e").exists()


@pytest.mark.slow
def test_auto_landmarks_are_proposed_and_written(canonical, template, tmp_path):
    """``--landmarks auto``: the automatic proposal runs in the landmarks stage, the job goes on
    with it and DIR gets the proposed landmarks.json; without the proposal, a clear refusal."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.pipeline.job import auto_landmarks_available

    target, _ = canonical
    out = tmp_path / "auto"
    result = faceapp_cli("run", str(target), "--landmarks", "auto", "--out", str(out), "--export", "curves",
                         "--emotions", "fear")
    if not auto_landmarks_available():
        assert result.returncode == 1
        line = result.stderr.strip().splitlines()[-1]
        assert line.startswith("faceapp: error:") and "auto" in line and "landmark file" in line
        return
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["landmarks"]["source"] == "auto" and report["outputs"]["landmarks"] == "landmarks.json"
    assert "sources" in report["landmarks"]["provenance"]
    proposed = read_landmarks(out / "landmarks.json", known_names=template.landmark_names)
    assert len(proposed) == 44
    assert report["registration"]["status"] == "ok"


def test_auto_landmarks_and_the_registration_share_one_surface_index(canonical, template, tmp_path, monkeypatch):
    """The proposal's index of the target serves the registration too (10 s each on a 3M-vertex scan)."""
    from faceapp.core.correspondence import SurfaceIndex

    built = []
    original = SurfaceIndex.from_mesh.__func__

    def counting(cls, mesh, **options):
        built.append(mesh.n_vertices)
        return original(cls, mesh, **options)

    monkeypatch.setattr(SurfaceIndex, "from_mesh", classmethod(counting))
    target, _ = canonical
    result = run_job(JobSettings(target=target, landmarks="auto", out_dir=tmp_path / "auto", exports=("shapes",)),
                     template=template)
    assert result.report["registration"]["status"] == "ok"
    assert built == [468]


def test_errors_of_the_job_are_faceapp_errors(template, canonical, tmp_path):
    target, landmarks = canonical
    with pytest.raises(MeshLoadError):
        run_job(JobSettings(target=tmp_path / "nothing.ply", landmarks=landmarks, out_dir=tmp_path / "o"))
    with pytest.raises(LandmarkError):
        run_job(JobSettings(target=target, landmarks=tmp_path / "nothing.json", out_dir=tmp_path / "o"))
    assert not (tmp_path / "o").exists()


def test_given_results_export_as_the_cli_does(template, fitted, tmp_path):
    """The GUI's export: its target, fit and transfer given; only the export stage runs, and the
    files are what a full job writes."""
    out = tmp_path / "gui"
    settings = JobSettings(out_dir=out, exports=("shapes", "curves"), emotions="surprise", frames=6)
    result = run_job(settings, template=template, target=fitted.target, landmarks=fitted.landmarks,
                     registration=fitted.registration, transfer=fitted.transfer)
    assert [s["status"] for s in result.report["stages"]] == ["given"] * 4 + ["done"]
    assert result.report["export"]["clips"] == {"surprise": {"frames": 6, "fps": 24.0}}
    a = (fitted.out_dir / "shapes" / "jawOpen.ply").read_bytes()
    assert (out / "shapes" / "jawOpen.ply").read_bytes() == a
    assert sorted(p.name for p in (out / "curves").iterdir()) == ["curves.json", "surprise.csv"]
    assert result.files["shapes"] == [out / "shapes"]
    # a transfer of another target is refused
    from faceapp.core.mesh import Mesh

    other = Mesh.points(np.zeros((5, 3)))
    with pytest.raises(JobSettingsError, match="target vertices"):
        run_job(settings, template=template, target=other, landmarks=fitted.landmarks,
                registration=fitted.registration, transfer=fitted.transfer)


def test_direct_mode_through_the_job_matches_indirect(template, fitted, tmp_path):
    """The default transfer is linear: transferring every frame gives the blended frames, but for
    the two per-shape corrections of the stored shapes (lid closure and unfolding)."""
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.transfer import transfer_to_target

    registration = fitted.registration.result
    plain = transfer_to_target(fitted.target, registration.dense, template, face_size=registration.face_size,
                               quality=False, unfold=False)

    def frames(mode, transfer):
        out = tmp_path / f"{mode}-{id(transfer)}"
        settings = JobSettings(out_dir=out, exports=("frames",), emotions="happiness", frames=4, mode=mode)
        run_job(settings, template=template, target=fitted.target, landmarks=fitted.landmarks,
                registration=fitted.registration, transfer=transfer)
        return np.stack([load_mesh(out / "frames" / "happiness" / f"frame_{i:04d}.ply").mesh.vertices
                         for i in range(1, 5)])

    direct, indirect = frames("direct", plain), frames("indirect", plain)
    # without unfolding, the lid closure is the only difference (happiness has no blink)
    scale = np.abs(indirect).max()
    assert np.abs(direct - indirect).max() <= 1e-4 * scale
    # with it, direct mode unfolds every frame as the stored shapes were: a frame that is one
    # source shape that folded gives that shape's stored (unfolded) deltas
    from faceapp.pipeline.transfer import LEVEL, source_deviations

    names, _, source = source_deviations(template, LEVEL)
    folds = fitted.transfer.quality["folds_removed"]
    folded = [n for n in names[:55] if n in folds["target"]["per_shape"] and not n.startswith("eyeBlink")]
    assert folded
    unfolding = fitted.transfer.frame_transfer(template, fitted.target)
    for name in folded[:3]:
        frame = unfolding(source[names.index(name)])
        stored = fitted.transfer.delta(name)
        plain_frame = plain.frame_transfer()(source[names.index(name)])
        assert np.abs(frame - stored).max() <= 1e-4 * scale, name
        assert np.abs(frame - plain_frame).max() > 1e-4 * scale, name
    # the stored (unfolded) shapes differ from the plain transfers only in the shapes that folded,
    # and there by less than half their own largest motion
    folds = fitted.transfer.quality["folds_removed"]
    folded = set(folds["template"]["per_shape"]) | set(folds["target"]["per_shape"])
    assert folded
    changed = 0
    for name in fitted.transfer.names:
        unfolded, transferred = fitted.transfer.delta(name), plain.delta(name)
        change = np.linalg.norm(unfolded - transferred, axis=1).max()
        if name not in folded:
            assert change == 0, name
        else:
            assert change <= 0.5 * np.linalg.norm(transferred, axis=1).max(), name
            changed += change > 0
    assert changed > 0


def test_faceapp_run_no_unfold_keeps_the_plain_transfer(canonical, fitted, tmp_path):
    """--no-unfold: the report says so and has no folds_removed; the shapes are the plain
    transfer's, which differ from the default's only in the shapes that folded."""
    target, landmarks = canonical
    out = tmp_path / "plain"
    result = faceapp_cli("run", str(target), "--landmarks", str(landmarks), "--out", str(out), "--no-unfold")
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["unfold"] is False and "folds_removed" not in report["quality"]
    assert "unfold" not in report["timings_s"]
    default = json.loads((fitted.out_dir / "report.json").read_text())
    assert default["settings"]["unfold"] is True and default["timings_s"]["unfold"] > 0
    folded = set(default["quality"]["folds_removed"]["template"]["per_shape"]) | \
        set(default["quality"]["folds_removed"]["target"]["per_shape"])
    # the command's summary line says what the unfolding did
    from faceapp.cli.commands.run import summary_lines

    found = sum(entry["triangles"] for entry in default["quality"]["folds_removed"].values())
    left = sum(entry["remaining"] for entry in default["quality"]["folds_removed"].values())
    assert f"opened {found - left} of {found} folds" in summary_lines(default, "out")
    assert "folds" not in result.stdout and "flipped triangles" in result.stdout
    from faceapp.io.meshes import load_mesh

    for name in ("jawOpen", "mouthSmile_L", "browInnerUp_L"):
        plain = load_mesh(out / "shapes" / f"{name}.ply").mesh.vertices
        unfolded = load_mesh(fitted.out_dir / "shapes" / f"{name}.ply").mesh.vertices
        assert np.array_equal(plain, unfolded) == (name not in folded), name
