"""The Export dialog: glb, frames, video, curves and shapes into a folder, with progress and cancel.

It runs :func:`export_job` in a worker thread: :func:`faceapp.pipeline.job.run_job`, the job
``faceapp run`` runs, given the window's target, landmarks, fit and transfer (so only its
export stage runs) and the project's clips: the folder gets what the CLI writes for the same
settings (``registration/``, ``report.json``, the exports). Nothing partial is left on failure or
cancel (the pipeline stages everything); a failure shows an error dialog and the window stays.
"""

from __future__ import annotations

import threading
from pathlib import Path

import faceapp.gui  # noqa: F401
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QCheckBox, QDialog, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout, QLabel,
                               QLineEdit, QListWidget, QListWidgetItem, QMessageBox, QProgressBar, QPushButton,
                               QVBoxLayout)

from faceapp.core.transfer_settings import TransferSettings
from faceapp.gui.workers import ProgressRelay, error_text, start_worker

FORMATS = (("glb", "glTF binary (.glb): morph targets and one animation per clip"),
           ("frames", "Frames: every frame as OBJ and PLY"),
           ("video", "Video: an MP4 per clip"),
           ("curves", "Curves: the AU curves as CSV and JSON"),
           ("shapes", "Shapes: every shape and AU at full weight (PLY)"))


def registration_of(results):
    """A :class:`faceapp.pipeline.register.TargetRegistration` standing for a saved fit
    (:class:`faceapp.session.project.FitResults`): what the job writes into ``registration/``."""
    from types import SimpleNamespace

    from faceapp.pipeline.register import TargetRegistration

    rest = (results.report or {}).get("registration", {}).get("rest_expression")
    result = SimpleNamespace(dense=results.conformed, coarse=results.conformed_coarse, face_size=results.face_size,
                             rest_expression=rest)
    return TargetRegistration(result=result, template_errors=results.template_errors, covered=results.covered,
                              report=results.report)


def export_job(target, landmarks, registration, transfer, template, clips, out_dir, formats, options=None,
               progress=None, cancel=None, name: str = "face", transfer_settings=None):
    """What the dialog runs in its worker: :func:`faceapp.pipeline.job.run_job` (``faceapp run``'s
    job) with the window's target (its mesh the one the expressions are on: cut open or not),
    landmarks, fit and transfer given, so only the export stage runs; returns {output: [written paths]}.

    progress : ``progress(fraction, message)``; cancel : ``cancel() -> bool``
    transfer_settings : the TransferSettings the transfer was made with (recorded in the report)
    """
    from faceapp.pipeline.job import JobSettings, run_job

    chosen = transfer_settings or TransferSettings()
    settings = JobSettings(out_dir=out_dir, landmarks=landmarks, exports=tuple(formats), clips=dict(clips),
                           registration_options=options, name=name, method=chosen.method,
                           unfold=chosen.unfold, cut_openings=chosen.cut_openings)
    relay = None if progress is None else (lambda event: progress(event.fraction, event.message))
    result = run_job(settings, relay, cancel, template=template, target=target, landmarks=landmarks,
                     registration=registration, transfer=transfer)
    return result.files


def cut_mesh_note(window) -> str:
    """What the exports write when the expressions are on the target cut open, or ""."""
    target, mesh = window.target, window.expression_mesh
    if target is None or mesh is None or mesh.n_vertices == target.mesh.n_vertices:
        return ""
    added = mesh.n_vertices - target.mesh.n_vertices
    return (f"The target is cut open along its closed lips and eyelids (Expressions step): the meshes "
            f"written have {mesh.n_vertices:,} vertices, the target's {target.mesh.n_vertices:,} first, in "
            f"their order, then {added:,} copies along the cut.")


class ExportDialog(QDialog):
    """Formats, clips and folder; Export runs in the background (see the module docstring)."""

    def __init__(self, window):
        super().__init__(window)
        self.window = window
        self.setWindowTitle("Export animation")
        self.setObjectName("export-dialog")
        self.worker = None
        self.result = None
        self.error = None
        self._cancel = threading.Event()
        self.relay = ProgressRelay(self)
        self.relay.progressed.connect(self._on_progress)
        layout = QVBoxLayout(self)
        box = QGroupBox("What to write")
        box_layout = QVBoxLayout(box)
        self.format_checks = {}
        for key, label in FORMATS:
            check = QCheckBox(label)
            check.setObjectName(f"export-{key}")
            check.setChecked(key in ("glb", "curves"))
            self.format_checks[key] = check
            box_layout.addWidget(check)
        layout.addWidget(box)
        self.mesh_note = QLabel(cut_mesh_note(window))
        self.mesh_note.setObjectName("export-mesh-note")
        self.mesh_note.setWordWrap(True)
        self.mesh_note.setVisible(bool(self.mesh_note.text()))
        layout.addWidget(self.mesh_note)
        self.clip_list = QListWidget()
        self.clip_list.setObjectName("export-clips")
        self.clip_list.setMaximumHeight(130)
        for clip_name in window.project.clips:
            item = QListWidgetItem(clip_name)
            item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
            item.setCheckState(Qt.CheckState.Checked)
            self.clip_list.addItem(item)
        form = QFormLayout()
        form.addRow("Clips", self.clip_list)
        folder_row = QHBoxLayout()
        self.folder_edit = QLineEdit()
        self.folder_edit.setObjectName("export-folder")
        self.folder_edit.setPlaceholderText("folder to write into")
        default = window.default_export_folder()
        if default is not None:
            self.folder_edit.setText(str(default))
        browse = QPushButton("Browse...")
        browse.clicked.connect(self.browse)
        folder_row.addWidget(self.folder_edit, 1)
        folder_row.addWidget(browse)
        form.addRow("Folder", folder_row)
        self.name_edit = QLineEdit("face")
        self.name_edit.setToolTip("The glb file's name (and its scene's)")
        form.addRow("Name", self.name_edit)
        layout.addLayout(form)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.progress.setValue(0)
        layout.addWidget(self.progress)
        self.message = QLabel("")
        self.message.setObjectName("export-message")
        self.message.setWordWrap(True)
        layout.addWidget(self.message)
        buttons = QHBoxLayout()
        buttons.addStretch(1)
        self.export_button = QPushButton("Export")
        self.export_button.setObjectName("export-run")
        self.export_button.setDefault(True)
        self.export_button.clicked.connect(self.start)
        self.cancel_button = QPushButton("Close")
        self.cancel_button.setObjectName("export-cancel")
        self.cancel_button.clicked.connect(self.cancel_or_close)
        buttons.addWidget(self.export_button)
        buttons.addWidget(self.cancel_button)
        layout.addLayout(buttons)
        self.resize(520, 520)

    # ------------------------------------------------------------------ choices
    def formats(self) -> list[str]:
        return [key for key, check in self.format_checks.items() if check.isChecked()]

    def set_formats(self, formats) -> None:
        for key, check in self.format_checks.items():
            check.setChecked(key in formats)

    def clips(self) -> dict:
        chosen = [self.clip_list.item(i).text() for i in range(self.clip_list.count())
                  if self.clip_list.item(i).checkState() == Qt.CheckState.Checked]
        return {name: self.window.project.clips[name] for name in chosen}

    def browse(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export into", self.folder_edit.text() or str(Path.home()))
        if folder:
            self.folder_edit.setText(folder)

    # ------------------------------------------------------------------ running
    @property
    def running(self) -> bool:
        return self.worker is not None

    def start(self) -> bool:
        """Start the export in the background; False (with the reason shown) when it cannot start."""
        window = self.window
        formats, clips = self.formats(), self.clips()
        folder = self.folder_edit.text().strip()
        problem = None
        if window.transfer is None:
            problem = "Nothing to export yet: run the fit (the expressions are transferred after it)."
        elif not formats:
            problem = "Choose at least one thing to write."
        elif not folder:
            problem = "Choose a folder to write into."
        elif not clips and any(f != "shapes" for f in formats):
            problem = "Choose at least one clip."
        if problem is not None:
            self.message.setText(problem)
            return False
        self._cancel.clear()
        self.result = self.error = None
        self.progress.setValue(0)
        self.message.setText("Exporting...")
        self.export_button.setEnabled(False)
        self.cancel_button.setText("Cancel")
        registration = window.registration if window.registration is not None else \
            registration_of(window.project.results)
        self.worker = start_worker(export_job, window.expression_target(), window.project.landmark_set(),
                                   registration, window.transfer, window.template, clips, folder, formats,
                                   options=window.project.options, progress=self.relay.report,
                                   cancel=self._cancel.is_set, name=self.name_edit.text().strip() or "face",
                                   transfer_settings=window.project.transfer_settings,
                                   on_return=self._on_done, on_error=self._on_error, on_finish=self._on_finish)
        window.set_busy("export", "Exporting")
        return True

    def cancel_or_close(self) -> None:
        if self.running:
            self._cancel.set()
            self.message.setText("Cancelling...")
        else:
            self.reject()

    def _on_progress(self, fraction: float, message: str) -> None:
        self.progress.setValue(int(round(1000 * fraction)))
        if message:
            self.message.setText(message)

    def _on_done(self, written) -> None:
        self.result = written
        count = sum(len(paths) for paths in written.values())
        self.progress.setValue(1000)
        self.message.setText(f"Wrote {count} files into {self.folder_edit.text()}")
        self.window.statusBar().showMessage(f"Exported {', '.join(written)} ({count} files)", 8000)

    def _on_error(self, error) -> None:
        from faceapp.errors import Cancelled, ExportCancelled

        self.error = error
        if isinstance(error, (Cancelled, ExportCancelled)):
            self.message.setText("Cancelled: nothing was written.")
            self.progress.setValue(0)
            return
        self.message.setText("The export failed: nothing was written.")
        QMessageBox.critical(self, "Export failed", error_text(error))

    def _on_finish(self) -> None:
        self.worker = None
        self.export_button.setEnabled(True)
        self.cancel_button.setText("Close")
        self.window.set_busy("export", None)

    def reject(self) -> None:
        if self.running:
            self._cancel.set()
            return
        super().reject()
