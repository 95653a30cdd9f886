"""scripts/install_vulkan.sh derives the bookworm-backports source from the machine's own apt source."""

import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "install_vulkan.sh"


def _derive(apt_etc):
    return subprocess.run(["bash", str(SCRIPT), "--print-source"], capture_output=True, text=True,
                          env={"APT_ETC": str(apt_etc), "PATH": "/usr/bin:/bin"}, timeout=30)


def test_deb822_source_gives_the_same_mirror_and_keyring(tmp_path):
    (tmp_path / "sources.list.d").mkdir()
    (tmp_path / "sources.list.d" / "debian.sources").write_text(
        "Types: deb\n# a snapshot comment\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\n"
        "Components: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n\n"
        "Types: deb\nURIs: http://mirror.example/debian-security\nSuites: bookworm-security\nComponents: main\n")
    result = _derive(tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        "Types: deb", "URIs: http://mirror.example/debian", "Suites: bookworm-backports", "Components: main",
        "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg"]


def test_one_line_sources_list(tmp_path):
    (tmp_path / "sources.list").write_text("deb http://other.example/debian bookworm main contrib\n")
    result = _derive(tmp_path)
    assert result.returncode == 0, result.stderr
    assert "URIs: http://other.example/debian" in result.stdout and "Signed-By" not in result.stdout


def test_no_debian_source_fails_with_a_reason(tmp_path):
    (tmp_path / "sources.list.d").mkdir()
    (tmp_path / "sources.list.d" / "node.sources").write_text("Types: deb\nURIs: https://x.example\nSuites: nodistro\n")
    result = _derive(tmp_path)
    assert result.returncode == 4 and "no Debian 'bookworm' apt source" in result.stderr
