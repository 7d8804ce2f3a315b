"""The headless demo: the whole job, stage by stage, on the bundled demo target.

``run_demo`` runs :data:`DEMO_STAGES` in order on one :class:`DemoRun`; each stage calls one
pipeline function, reads what earlier stages left in ``run.results``, writes its files into
``run.out_dir`` and adds its section to ``run.report``. The report is written last,
atomically, as ``report.json``. Stages today: template, target, landmarks (automatic
proposal), register, transfer (every shape and AU, ``shapes/``), export (the emotion clips
as ``face.glb``); later parts append theirs to :data:`DEMO_STAGES`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import faceapp

REPORT_NAME = "report.json"
LANDMARKS_NAME = "landmarks.json"
REGISTRATION_FOLDER = "registration"
REPORT_FORMAT = "faceapp-demo-report"
REPORT_VERSION = 1


def demo_target_path() -> Path:
    """The bundled demo target (Demosthenes, CC BY 4.0; see resources/demo/README.md)."""
    return faceapp.resources_dir() / "demo" / "demosthenes.obj"


@dataclass(eq=False)
class DemoRun:
    """One demo run: where it writes, what it runs on, what stages produced so far."""

    out_dir: Path
    target_path: Path
    report: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)

    @property
    def report_path(self) -> Path:
        return self.out_dir / REPORT_NAME


def template_stage(run: DemoRun) -> None:
    """Load the template face (``results["template"]``) and report its size."""
    from faceapp.io.template import load_template

    template = load_template()
    run.results["template"] = template
    run.report["template"] = {"coarse_vertices": template.coarse.n_vertices,
                              "dense_vertices": template.dense.n_vertices,
                              "landmarks": len(template.landmark_names),
                              "aus": len(template.aus), "shapes": len(template.dense.shape_names)}


def target_stage(run: DemoRun) -> None:
    """Load the target and describe it (``results["target"]``, ``report["target"]``)."""
    from faceapp.pipeline.target import load_target, target_summary

    target = load_target(run.target_path)
    run.results["target"] = target
    run.report["target"] = target_summary(target)


def landmarks_stage(run: DemoRun) -> None:
    """Propose the 44 landmarks with the face detector (``landmarks.json``)."""
    from faceapp.io.landmarks import write_landmarks
    from faceapp.pipeline.propose import propose_landmarks

    proposal = propose_landmarks(run.results["target"].mesh)
    landmarks = proposal.landmark_set()
    write_landmarks(run.out_dir / LANDMARKS_NAME, landmarks)
    run.results["landmarks"] = landmarks
    run.report["landmarks"] = {"count": len(proposal.names), "flagged": list(proposal.flagged),
                               "seconds": round(proposal.seconds, 3)}
    run.report["outputs"]["landmarks"] = LANDMARKS_NAME


def register_stage(run: DemoRun) -> None:
    """Fit the template to the target (``registration/``: conformed template, errors, report)."""
    from faceapp.pipeline.register import run_registration, write_registration

    template = run.results["template"]
    registration = run_registration(run.results["target"].mesh, run.results["landmarks"], None,
                                    template, landmarks_path=str(run.out_dir / LANDMARKS_NAME))
    write_registration(run.out_dir / REGISTRATION_FOLDER, registration, template)
    run.results["registration"] = registration
    run.report["registration"] = registration.report["registration"]
    run.report["outputs"]["registration"] = f"{REGISTRATION_FOLDER}/"


def transfer_stage(run: DemoRun) -> None:
    """Transfer every source shape and AU onto the target (``shapes/<name>.ply``).

    A scan's lips and lids are usually one fused surface (the demo bust's are): they are cut
    open along the fitted template's lip and lid lines first, so the mouth and eyes can open
    (``faceapp run --cut-openings``).
    """
    from faceapp.pipeline.transfer import cut_openings, transfer_to_target, write_shapes

    template = run.results["template"]
    result = run.results["registration"].result
    target, cut = cut_openings(run.results["target"].mesh, result.dense, template, face_size=result.face_size)
    transfer = transfer_to_target(target, result.dense, template, face_size=result.face_size)
    write_shapes(run.out_dir, target, transfer)
    run.results["animated_target"] = target
    run.results["transfer"] = transfer
    run.report["transfer"] = dict(transfer.report(), cut_openings=cut)
    run.report["quality"] = transfer.quality
    run.report["outputs"]["shapes"] = "shapes/"


def export_stage(run: DemoRun) -> None:
    """Animate the shipped emotion clips on the target and write them as one glb."""
    from faceapp.io.emotions import load_emotions
    from faceapp.pipeline.export import export_animation

    transfer = run.results["transfer"]
    clips = load_emotions(known_keys=set(transfer.names))
    result = export_animation(run.results["animated_target"], transfer.names, transfer.target_deltas, clips,
                              run.out_dir, formats=("glb",))
    run.report["export"] = {"clips": sorted(clips)}
    run.report["outputs"].update({fmt: [str(path.relative_to(run.out_dir)) for path in paths]
                                  for fmt, paths in result.files.items()})


DemoStage = Callable[[DemoRun], None]

# (name, stage) in run order; later parts append theirs.
DEMO_STAGES: list[tuple[str, DemoStage]] = [
    ("template", template_stage),
    ("target", target_stage),
    ("landmarks", landmarks_stage),
    ("register", register_stage),
    ("transfer", transfer_stage),
    ("export", export_stage),
]


def run_demo(out_dir, target_path=None, progress: Callable[[str], None] | None = None) -> DemoRun:
    """Run every demo stage on ``target_path`` (default: the bundled target) into ``out_dir``.

    Returns the finished run; ``run.report_path`` is the written ``report.json``. A stage's
    :class:`faceapp.errors.FaceappError` propagates (nothing is reported as done that failed).
    """
    from faceapp.io.atomic import atomic_write_text

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = DemoRun(out_dir=out_dir, target_path=Path(target_path or demo_target_path()))
    run.report.update({"format": REPORT_FORMAT, "version": REPORT_VERSION,
                       "faceapp": faceapp.__version__, "target_file": str(run.target_path),
                       "stages": [], "outputs": {}})
    for name, stage in DEMO_STAGES:
        if progress is not None:
            progress(f"demo: {name}")
        start = time.perf_counter()
        stage(run)
        run.report["stages"].append({"name": name, "seconds": round(time.perf_counter() - start, 3)})
    atomic_write_text(run.report_path, json.dumps(run.report, indent=2) + "\n")
    return run
