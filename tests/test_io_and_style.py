"""Atomic writes leave nothing half-written; the package's docstrings pass one checked format."""

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_crit.core.io import atomic_torch_save, atomic_write_json, atomic_write_text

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


def test_atomic_writes_get_the_mode_a_plain_open_gives_not_tempfiles_private_one(tmp_path):
    old_umask = os.umask(0o022)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        written = [atomic_write_text(tmp_path / "a.md", "x"), atomic_write_json(tmp_path / "b.json", {}),
                   atomic_torch_save({"w": 1}, tmp_path / "c.pt")]
        assert {stat.S_IMODE(p.stat().st_mode) for p in written} == {stat.S_IMODE(plain.stat().st_mode)} == {0o644}
        os.umask(0o077)  # a private umask gives private files
        assert stat.S_IMODE(atomic_write_text(tmp_path / "d.md", "x").stat().st_mode) == 0o600
    finally:
        os.umask(old_umask)
    kept = tmp_path / "kept.json"
    kept.write_text("{}")
    kept.chmod(0o640)
    atomic_write_json(kept, {"new": 1})  # replacing a file keeps its mode, as open(path, "w") would
    assert stat.S_IMODE(kept.stat().st_mode) == 0o640 and json.loads(kept.read_text()) == {"new": 1}


@pytest.mark.skipif(shutil.which("ruff") is None and not (Path(sys.executable).parent / "ruff").exists(),
                    reason="ruff not installed (dev extra)")
def test_docstrings_follow_google_convention():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    out = subprocess.run([ruff, "check", "torchrl_crit", "lerobot_ext"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
