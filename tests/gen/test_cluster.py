"""Ray-backed generation (SPEC §11): same arrays as local, same resume, clean failures."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.helpers.cli import assert_one_line_error, run_cli
from tests.helpers.gen import arrays, small_toml

pytest.importorskip("ray", reason="the cluster extra is not installed: pip install -e '.[cluster]'")


def _scenario(tmp_path):
    return small_toml(tmp_path / "small.toml")


def test_ray_local_cluster_of_two_matches_local_generation(tmp_path):
    scenario = _scenario(tmp_path)
    local, on_ray = tmp_path / "local.h5", tmp_path / "ray.h5"
    assert run_cli("gen", "--scenario", scenario, "--workers", 1, "--out", local).returncode == 0
    proc = run_cli("gen", "--scenario", scenario, "--backend", "ray", "--workers", 2, "--out", on_ray)
    assert proc.returncode == 0, proc.stderr
    a, b = arrays(local), arrays(on_ray)
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key


def test_killed_ray_driver_resumes_to_the_same_file(tmp_path):
    scenario = _scenario(tmp_path)
    reference = tmp_path / "reference.h5"
    assert run_cli("gen", "--scenario", scenario, "--workers", 1, "--out", reference).returncode == 0
    out = tmp_path / "killed.h5"
    cmd = [sys.executable, "-m", "hybridmech", "gen", "--scenario", str(scenario), "--backend", "ray", "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    journal = tmp_path / "killed.h5.partial.journal"
    deadline = time.time() + 180
    while time.time() < deadline and (not journal.exists() or len(journal.read_text().splitlines()) < 2):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and the Ray processes it started
    proc.wait()
    assert not out.exists()
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    a, b = arrays(reference), arrays(out)
    for key in a:
        assert np.array_equal(a[key], b[key]), key


def test_unreachable_address_fails_fast(tmp_path):
    started = time.monotonic()
    proc = run_cli("gen", "--backend", "ray", "--address", "127.0.0.1:1", "--episodes", 1, "--out", tmp_path / "x.h5")
    assert time.monotonic() - started < 30
    assert_one_line_error(proc, "cannot reach a Ray cluster", "127.0.0.1:1")


def test_address_needs_ray_backend(tmp_path):
    assert_one_line_error(run_cli("gen", "--address", "127.0.0.1:6379", "--episodes", 1, "--out", tmp_path / "x.h5"), "--backend ray")


def test_without_ray_the_error_says_how_to_get_it(tmp_path):
    code = "import sys; sys.modules['ray'] = None; sys.argv = ['hybridmech'] + sys.argv[1:]; from hybridmech.cli import main; main()"
    proc = subprocess.run(
        [sys.executable, "-c", code, "gen", "--backend", "ray", "--episodes", "1", "--out", str(tmp_path / "x.h5")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert_one_line_error(proc, "pip install 'hybridmech[cluster]'")
