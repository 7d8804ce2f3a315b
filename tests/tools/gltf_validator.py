"""Run the Khronos glTF validator (npm ``gltf-validator``) on a file from pytest.

``validate_gltf(path)`` returns the validator's JSON report; ``assert_valid_gltf(path)``
fails the test when the report has any error and reports its warnings through
``warnings.warn`` (they show in pytest's summary). The validator comes from the project's
``package.json`` (``npm ci``, which ``./dev setup`` runs); without it the test fails with
that instruction rather than passing unchecked.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import warnings
from pathlib import Path

import pytest

SCRIPT = Path(__file__).with_name("validate_gltf.mjs")
PROJECT = Path(__file__).resolve().parent.parent.parent


def validate_gltf(path) -> dict:
    """The validator's report (a dict) for the .glb/.gltf at ``path``."""
    node = shutil.which("node")
    if node is None:
        pytest.fail("node is not installed: the glTF validator needs Node.js (./dev setup installs it)", pytrace=False)
    if not (PROJECT / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("gltf-validator is not installed: run `npm ci` in the project folder (./dev setup does)",
                    pytrace=False)
    result = subprocess.run([node, str(SCRIPT), str(path)], capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        pytest.fail(f"the glTF validator could not run on {path}: {result.stderr.strip()}", pytrace=False)
    return json.loads(result.stdout)


def issue_lines(report: dict, severity: int) -> list[str]:
    """'CODE at POINTER: message' for every issue of the given severity (0 error, 1 warning, 2 info, 3 hint)."""
    return [f"{m['code']} at {m.get('pointer', '?')}: {m['message']}"
            for m in report["issues"]["messages"] if m["severity"] == severity]


def assert_valid_gltf(path) -> dict:
    """Fail unless the validator reports zero errors; warn with its warnings; return the report."""
    report = validate_gltf(path)
    errors = issue_lines(report, 0)
    assert report["issues"]["numErrors"] == 0, f"{len(errors)} glTF validation error(s):\n" + "\n".join(errors[:20])
    for line in issue_lines(report, 1):
        warnings.warn(f"glTF validator warning: {line}", stacklevel=2)
    return report
