"""The Rust unit tests of the core run as part of the Python test suite."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from conftest import REPO


@pytest.mark.timeout(1500)
def test_cargo_test_passes():
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.skip("cargo is not on PATH: the Rust unit tests cannot run here (they must in CI)")
    proc = subprocess.run([cargo, "test", "--quiet"], cwd=REPO, capture_output=True, text=True,
                          timeout=1400)
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, f"cargo test failed (exit {proc.returncode}):\n{tail}"
    assert "test result: ok" in proc.stdout, f"cargo test ran no test:\n{tail}"
