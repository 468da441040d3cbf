"""The set-up (`Makefile`, `scripts/ensure_system_deps.sh`): `make demo` installs no web browser, only
the test set-up installs Chromium (and says so)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "ensure_system_deps.sh"


def _dry_run(target: str, tmp_path: Path) -> str:
    """The commands `make TARGET` would run on a fresh clone (a venv that does not exist yet)."""
    if shutil.which("make") is None:
        pytest.skip("needs make")
    r = subprocess.run(
        ["make", "-n", "-C", str(ROOT), target, f"VENV={tmp_path / 'fresh-venv'}"],
        capture_output=True,
        text=True,
        check=True,
    )
    return r.stdout


def test_make_demo_installs_no_browser_and_make_test_does(tmp_path):
    demo = _dry_run("demo", tmp_path)
    assert "ensure_system_deps.sh" in demo and "deepmvs demo" in demo
    assert "--test" not in demo and "chromium" not in demo.lower()
    for target in ("test", "test-fast"):
        assert "ensure_system_deps.sh --test" in _dry_run(target, tmp_path)


def _fake_system(tmp_path: Path) -> tuple[dict[str, str], Path]:
    """A PATH where libusb is present, chromium is absent and apt-get only records its arguments."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "apt-calls"
    bin_dir.mkdir()
    for tool in ("grep", "id"):
        found = shutil.which(tool)
        assert found, tool
        (bin_dir / tool).symlink_to(found)
    scripts = {
        "ldconfig": "echo '\tlibusb-1.0.so.0 (libc6,x86-64) => /lib/libusb-1.0.so.0'",
        "apt-get": f'echo "$*" >> {calls}',
        "sudo": '"$@"',
    }
    for name, body in scripts.items():
        (bin_dir / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_dir / name).chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k != "DEEPMVS_SKIP_CHROMIUM"}
    env["PATH"] = str(bin_dir)
    return env, calls


@pytest.mark.parametrize("flag", ["", "--test"])
def test_only_the_test_set_up_installs_chromium_and_says_so(tmp_path, flag):
    env, calls = _fake_system(tmp_path)
    sh = shutil.which("sh")
    r = subprocess.run([sh, str(SCRIPT), *([flag] if flag else [])], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    installed = calls.read_text() if calls.exists() else ""
    if flag:
        assert "install" in installed and "chromium" in installed
        assert "test set-up" in r.stderr and "report rendering test" in r.stderr
    else:
        assert "chromium" not in installed and r.stderr == ""
    # the opt-out still holds for the test set-up
    calls.unlink(missing_ok=True)
    r = subprocess.run(
        [sh, str(SCRIPT), "--test"], env={**env, "DEEPMVS_SKIP_CHROMIUM": "1"}, capture_output=True
    )
    assert r.returncode == 0 and not calls.exists()
