"""A non-editable install in a fresh venv ships the MJCF and runs from anywhere."""

import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from tests.helpers.cli import ROOT


@pytest.mark.slow
def test_wheel_install_renders_from_another_directory(tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # the dependencies come from this interpreter's site-packages (a path, not a site dir: its
    # editable-install hook is not loaded), so only the wheel itself is built and installed
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], capture_output=True, text=True, check=True)
    (Path(site.stdout.strip()) / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    pip = [str(py), "-m", "pip", "install", "-q", "--no-deps"]
    subprocess.run([*pip, str(ROOT)], check=True, timeout=900)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = subprocess.run(
        [str(env_dir / "bin" / "hybridmech"), "model", "show", "--dof", "6", "--png", "x.png"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert (elsewhere / "x.png").stat().st_size > 10_000
    where = subprocess.run(
        [str(py), "-c", "import hybridmech.core.resources as r; print(r.data_dir('models_xml'))"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        check=True,
    )
    assert str(env_dir) in where.stdout, "the MJCF comes from the wheel, not the checkout"
    assert sys.prefix != str(env_dir)
