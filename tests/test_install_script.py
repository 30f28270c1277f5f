"""``scripts/install_system_deps.sh``: which Debian mirror it adds bookworm-backports on, and its exit codes.

The script runs as a real bash subprocess on temporary copies of the apt source layouts met in practice
(``APT_ETC`` points it there; ``--print-mirror`` prints the mirror it would use and stops). No test runs
apt-get or touches the machine's /etc/apt.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "install_system_deps.sh"
MIRROR = "http://deb.example.invalid/debian"
KEYRING = "/usr/share/keyrings/debian-archive-keyring.gpg"

DEBIAN_SOURCES = f"""\
Types: deb
# {MIRROR}/snapshot
URIs: {MIRROR}
Suites: bookworm bookworm-updates
Components: main
Signed-By: {KEYRING}

Types: deb
URIs: http://deb.example.invalid/debian-security
Suites: bookworm-security
Components: main
Signed-By: {KEYRING}
"""
# a third-party repository for Debian bookworm whose file sorts before debian.sources
DOCKER_SOURCES = """\
Types: deb
URIs: https://download.example.invalid/linux/debian
Suites: bookworm
Components: stable
Architectures: amd64
Signed-By: /etc/apt/keyrings/docker.asc
"""
CLASSIC_LIST = f"""\
# deb {MIRROR} bookworm main  (commented out)
deb http://security.example.invalid/debian-security bookworm-security main
deb {MIRROR} bookworm main
deb {MIRROR} bookworm-updates main
"""
CLASSIC_LIST_WITH_OPTIONS = f"""\
deb-src {MIRROR} bookworm main
deb [ arch=amd64 signed-by=/etc/apt/keyrings/vendor.gpg ] http://vendor.example.invalid/debian bookworm main
deb [arch=amd64 signed-by={KEYRING}] http://mirror.example.invalid/debian bookworm main contrib
deb [arch=amd64 signed-by={KEYRING}] http://mirror.example.invalid/debian-security bookworm-security main
"""

LAYOUTS = {
    "deb822_debian_sources_only": ({"sources.list.d/debian.sources": DEBIAN_SOURCES}, MIRROR),
    "classic_sources_list_only": ({"sources.list": CLASSIC_LIST}, MIRROR),
    "classic_with_options": ({"sources.list": CLASSIC_LIST_WITH_OPTIONS}, "http://mirror.example.invalid/debian"),
    "third_party_sorts_first": ({"sources.list.d/a-docker.sources": DOCKER_SOURCES,
                                 "sources.list.d/debian.sources": DEBIAN_SOURCES}, MIRROR),
    # a vendor repository with a `main` component for bookworm, signed with its own key, also sorts first
    "vendor_main_sorts_first": ({
        "sources.list.d/a-vendor.sources": "Types: deb\nURIs: http://vendor.example.invalid/debian\n"
                                           "Suites: bookworm\nComponents: main\n"
                                           "Signed-By: /etc/apt/keyrings/vendor.gpg\n",
        "sources.list.d/debian.sources": DEBIAN_SOURCES}, MIRROR),
    # a disabled stanza and a source list of another distribution release are skipped
    "disabled_and_other_release": ({"sources.list.d/debian.sources": f"""\
Enabled: no
Types: deb
URIs: http://old.example.invalid/debian
Suites: bookworm
Components: main
Signed-By: {KEYRING}

Types: deb
URIs: http://old.example.invalid/debian
Suites: bullseye
Components: main

Types: deb-src
URIs: http://src.example.invalid/debian
Suites: bookworm
Components: main

types: deb
uris: {MIRROR} http://second.example.invalid/debian
suites: bookworm
components: contrib main
"""}, MIRROR),
}

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _apt_etc(tmp_path: Path, files: dict[str, str]) -> Path:
    etc = tmp_path / "apt"
    (etc / "sources.list.d").mkdir(parents=True)
    for rel, text in files.items():
        (etc / rel).write_text(text)
    return etc


def _run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], env={**os.environ, **(env or {})},
                          capture_output=True, text=True, timeout=30)


def _run_as_nobody(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """The script run as user ``nobody``, from a world-readable copy (the checkout may sit in a folder only
    its owner can enter, as ``mktemp -d`` makes them) and from ``/``."""
    where = Path(tempfile.mkdtemp(prefix="dmpo-script-"))
    try:
        where.chmod(0o755)
        script = where / SCRIPT.name
        shutil.copy(SCRIPT, script)
        script.chmod(0o755)
        return subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "bash", str(script),
                               *args], env={**os.environ, **(env or {})}, cwd="/", capture_output=True, text=True,
                              timeout=30)
    finally:
        shutil.rmtree(where)


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_print_mirror_picks_the_debian_mirror(layout, tmp_path):
    files, want = LAYOUTS[layout]
    etc = _apt_etc(tmp_path, files)
    before = {p: p.read_text() for p in etc.rglob("*") if p.is_file()}
    proc = _run("--print-mirror", env={"APT_ETC": str(etc)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == want + "\n", (proc.stdout, proc.stderr)
    assert {p: p.read_text() for p in etc.rglob("*") if p.is_file()} == before  # nothing written


def test_no_debian_mirror_is_one_clear_line(tmp_path):
    etc = _apt_etc(tmp_path, {"sources.list.d/a-docker.sources": DOCKER_SOURCES})
    proc = _run("--print-mirror", env={"APT_ETC": str(etc)})
    assert proc.returncode == 1 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "no Debian mirror for bookworm" in lines[0] and str(etc) in lines[0]
    proc = _run("--print-mirror", env={"APT_ETC": str(tmp_path / "absent")})  # no sources at all
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


needs_root_debian = pytest.mark.skipif(
    not (hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("setpriv") and shutil.which("dpkg-query")
         and Path("/etc/debian_version").is_file()),
    reason="runs the script as another user on a Debian machine (needs root, setpriv, dpkg)")


@needs_root_debian
def test_not_root_with_packages_missing_fails_with_what_to_do():
    """An empty dpkg database (DPKG_ADMINDIR, read by the real dpkg-query): nothing installed."""
    empty = Path(tempfile.mkdtemp(prefix="dmpo-dpkg-"))
    try:
        empty.chmod(0o755)
        proc = _run_as_nobody(env={"DPKG_ADMINDIR": str(empty)})
        assert proc.returncode == 1, (proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, proc.stderr
        assert "not root" in lines[0] and "sudo" in lines[0] and "mesa-vulkan-drivers" in lines[0]
        assert "DMPO_SKIP_SYSTEM_DEPS=1" in lines[0]
        # the documented way out for a machine that does not need them (a GPU Vulkan driver, no ManiSkill)
        proc = _run_as_nobody(env={"DPKG_ADMINDIR": str(empty), "DMPO_SKIP_SYSTEM_DEPS": "1"})
        assert proc.returncode == 0 and "skipped" in proc.stderr, proc.stderr
    finally:
        shutil.rmtree(empty)


@needs_root_debian
def test_installed_packages_are_reported_without_root():
    mesa = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "mesa-vulkan-drivers"], capture_output=True, text=True)
    if mesa.returncode != 0 or not mesa.stdout.split(":")[-1].split(".")[0].isdigit() \
            or int(mesa.stdout.split(":")[-1].split(".")[0]) < 25:
        pytest.skip("this machine has no Mesa >= 25 installed")
    proc = _run_as_nobody()
    assert proc.returncode == 0, proc.stderr
    assert "present" in proc.stdout and f"Mesa {int(mesa.stdout.split(':')[-1].split('.')[0])}" in proc.stdout


def _is_bookworm() -> bool:
    try:
        return "VERSION_CODENAME=bookworm" in Path("/etc/os-release").read_text().split()
    except OSError:
        return False


BACKPORTS = ("Types: deb\nURIs: {uri}\nSuites: bookworm-backports\nComponents: main\n"
             f"Signed-By: {KEYRING}\n")


@needs_root_debian
@pytest.mark.skipif(not _is_bookworm(), reason="the bookworm-backports step runs on Debian 12 only")
@pytest.mark.parametrize("case", ["none", "wrong_uri_from_an_earlier_run", "ours_correct", "users_own"])
def test_dry_run_as_root_adds_repairs_or_keeps_bookworm_backports(case, tmp_path):
    """Root, nothing installed (an empty dpkg database), DRY_RUN=1: the source it would write, nothing written.
    An apt-get that fails first on PATH guards against a real install should DRY_RUN ever be ignored."""
    files = {"sources.list.d/a-docker.sources": DOCKER_SOURCES, "sources.list.d/debian.sources": DEBIAN_SOURCES}
    if case == "wrong_uri_from_an_earlier_run":
        files["sources.list.d/dmpo-backports.sources"] = BACKPORTS.format(uri="https://download.example.invalid/linux/debian")
    elif case == "ours_correct":
        files["sources.list.d/dmpo-backports.sources"] = BACKPORTS.format(uri=MIRROR)
    elif case == "users_own":
        files["sources.list.d/debian.sources"] = DEBIAN_SOURCES.replace(
            "Suites: bookworm bookworm-updates", "Suites: bookworm bookworm-updates bookworm-backports")
    etc = _apt_etc(tmp_path, files)
    before = {p: p.read_text() for p in etc.rglob("*") if p.is_file()}
    guard = tmp_path / "bin"
    guard.mkdir()
    (guard / "apt-get").write_text("#!/bin/sh\necho 'apt-get must not run in tests' >&2\nexit 99\n")
    (guard / "apt-get").chmod(0o755)
    dpkg = tmp_path / "dpkg"
    dpkg.mkdir()
    proc = _run(env={"APT_ETC": str(etc), "DRY_RUN": "1", "DPKG_ADMINDIR": str(dpkg),
                     "PATH": f"{guard}:{os.environ['PATH']}"})
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    would_write = [line for line in proc.stdout.splitlines() if "would write" in line]
    if case in ("none", "wrong_uri_from_an_earlier_run"):
        assert would_write == [f"[system-deps] DRY_RUN: would write bookworm-backports on {MIRROR} to "
                               f"{etc}/sources.list.d/dmpo-backports.sources"], proc.stdout
    else:
        assert would_write == [], proc.stdout
    assert "would run apt-get update; apt-get install -y -t bookworm-backports mesa-vulkan-drivers" in proc.stdout
    assert {p: p.read_text() for p in etc.rglob("*") if p.is_file()} == before  # nothing written
