"""Atomic writes leave nothing half-written; the package's docstrings pass one checked format."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_crit.core.io import atomic_write_json, atomic_write_text

ROOT = Path(__file__).resolve().parents[1]


def test_atomic_write_replaces_whole_file(tmp_path):
    target = atomic_write_text(tmp_path / "a" / "report.md", "old")
    atomic_write_json(target, {"x": 1})
    assert json.loads(target.read_text()) == {"x": 1}
    assert [p.name for p in target.parent.iterdir()] == ["report.md"]


def test_failed_write_keeps_old_content_and_no_temp(tmp_path):
    target = atomic_write_text(tmp_path / "results.json", '{"ok": true}')
    with pytest.raises(TypeError):
        atomic_write_json(target, {"bad": object()})  # not serialisable: fails before writing
    assert target.read_text() == '{"ok": true}'
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


@pytest.mark.skipif(shutil.which("ruff") is None and not (Path(sys.executable).parent / "ruff").exists(),
                    reason="ruff not installed (dev extra)")
def test_docstrings_follow_google_convention():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    out = subprocess.run([ruff, "check", "torchrl_crit", "lerobot_ext"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
