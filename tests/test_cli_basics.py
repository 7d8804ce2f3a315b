"""The ``faceapp`` command: fast help, exit codes, the gui and demo sub-commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

HEAVY_MODULES = ("numpy", "scipy", "trimesh", "PySide6", "shiboken6", "qtpy", "pyvista",
                 "pyvistaqt", "superqt", "vtk", "vtkmodules", "imageio", "pygltflib")


def faceapp(*args, env=None, timeout=120):
    """Run ``python -m faceapp ARGS`` in a fresh process."""
    return subprocess.run([sys.executable, "-m", "faceapp", *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


def test_help_imports_nothing_heavy():
    code = (
        "import json, sys, time\n"
        "start = time.perf_counter()\n"
        "from faceapp.cli.main import main\n"
        "try:\n"
        "    main(['--help'])\n"
        "except SystemExit as exit:\n"
        "    code = exit.code\n"
        f"heavy = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY_MODULES!r}))\n"
        "print(json.dumps([code, heavy, time.perf_counter() - start]), file=sys.stderr)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    code, heavy, seconds = json.loads(result.stderr.strip().splitlines()[-1])
    assert code == 0
    assert heavy == [], f"`faceapp --help` imports {heavy}"
    assert "usage: faceapp" in result.stdout
    for command in ("gui", "demo"):
        assert command in result.stdout
    print(f"faceapp --help: {seconds * 1000:.0f} ms in-process")


def test_exit_codes(tmp_path):
    assert faceapp("--version").returncode == 0
    assert faceapp("--help").returncode == 0
    assert faceapp().returncode == 2                      # no command: usage
    assert faceapp("--no-such-option").returncode == 2
    assert faceapp("no-such-command").returncode == 2
    assert faceapp("demo", "--out").returncode == 2       # option without its value
    missing = faceapp("gui", str(tmp_path / "missing.obj"))
    assert missing.returncode == 1
    lines = missing.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("faceapp: error:") and "missing.obj" in lines[0]


def test_gui_without_a_display_fails_with_a_reason():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    result = faceapp("gui", env=env)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no display" in lines[0] and "--headless" in lines[0]


@pytest.mark.slow
def test_headless_demo_runs_the_whole_job(tmp_path):
    """`faceapp demo --headless` (with a display present: the flag alone keeps the GUI shut)
    runs the job on the bundled target with its landmark file and writes every export."""
    from faceapp.io.export_video import read_video_properties
    from faceapp.pipeline.job import STAGES
    from tests.tools.gltf_validator import assert_valid_gltf

    out = tmp_path / "demo out"
    result = faceapp("demo", "--headless", "--out", str(out), timeout=900)
    assert result.returncode == 0, result.stderr
    report_path = out / "report.json"
    assert result.stdout.strip() == str(report_path)
    report = json.loads(report_path.read_text())
    assert report["format"] == "faceapp-job-report" and report["version"] == 1
    assert [stage["name"] for stage in report["stages"]] == list(STAGES)
    assert "ryanfb" in report["demo"]["attribution"] and "CC BY 4.0" in report["demo"]["attribution"]
    assert report["template"]["landmarks"] == 44
    target = report["target"]
    assert (target["file"], target["kind"], target["vertices"], target["faces"]) == \
        ("demosthenes.obj", "triangles", 8394, 16719)
    assert target["parts"] == 1 and target["holes"] == 1  # the open base of the bust
    assert report["landmarks"]["count"] == 44 and report["landmarks"]["source"] == "file"
    assert report["registration"]["status"] == "ok", report["registration"]
    assert report["registration"]["fit_error"]["p95"] < 0.05  # fraction of the face size
    assert report["transfer"]["shape_count"] >= 55 + 29
    assert report["transfer"]["cut_openings"]["mouth"]["cut_vertices"] > 0  # the scan's fused lips
    for name, relative in report["outputs"].items():
        for path in [relative] if isinstance(relative, str) else relative:
            assert (out / path).exists(), f"{name}: {path} is missing"
    assert (out / "registration" / "conformed.ply").is_file()
    assert (out / "shapes" / "jawOpen.ply").is_file() and (out / "shapes" / "AU12.ply").is_file()
    assert_valid_gltf(out / report["outputs"]["glb"][0])
    clips = report["export"]["clips"]
    assert set(clips) == {"happiness", "surprise", "fear", "disgust", "anger", "sadness"}
    for clip, timing in clips.items():
        assert read_video_properties(out / "video" / f"{clip}.mp4") == (timing["frames"], timing["fps"])
        assert len(list((out / "frames" / clip).glob("frame_*.obj"))) == timing["frames"]
        assert (out / "curves" / f"{clip}.csv").is_file()
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


def test_demo_without_a_display_runs_headless(tmp_path):
    """No display and no --headless: the demo says it runs headless (an --out that is a file
    stops it right there, before any stage)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    result = faceapp("demo", "--out", str(not_a_folder), env=env)
    assert "running the demo headless" in result.stderr
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].startswith("faceapp: error:")


def test_demo_on_a_bad_target_fails_and_writes_no_report(tmp_path, make_file):
    from faceapp.errors import MeshLoadError
    from faceapp.pipeline.demo import run_demo

    bad = make_file("bad.obj", "v 0 0 0\nf 1 2 3\n")
    with pytest.raises(MeshLoadError):
        run_demo(tmp_path / "out", target_path=bad)
    assert not (tmp_path / "out" / "report.json").exists()


def test_demo_target_is_bundled_with_its_attribution():
    from faceapp.pipeline.demo import demo_target_path

    path = demo_target_path()
    assert path.is_file()
    readme = (path.parent / "README.md").read_text(encoding="utf-8")
    assert "CC BY 4.0" in readme and "ryanfb" in readme
