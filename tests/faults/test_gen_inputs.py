"""Bad input to ``gen`` and ``verify``, and two writers on one output: each ends in one line
with no traceback and a non-zero exit, leaves nothing behind, or succeeds correctly."""

import os
import subprocess
import sys
import time

import pytest

from tests.gen.test_data_unchanged import digest
from tests.helpers.cli import ROOT, assert_one_line_error, run_cli
from tests.helpers.models import FOUR_BAR

DEGENERATE = {
    "no joints": ('<mujoco><worldbody><body name="a"><geom type="sphere" size=".1"/></body></worldbody></mujoco>', "no joints"),
    "NaN position": (FOUR_BAR.replace('pos="0.4 0 1"', 'pos="0.4 nan 1"'), "non-finite"),
    "infinite size": (FOUR_BAR.replace('size="0.02"', 'size="inf"'), "m.xml"),
}
SHORT = ("--episodes", 1, "--duration", 1.2, "--workers", 1)


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.suffix != ".xml" and p.suffix != ".toml")


@pytest.mark.parametrize("case", ["no joints", "NaN position", "infinite size"])
def test_a_degenerate_model_is_one_line_and_leaves_nothing(tmp_path, case):
    text, words = DEGENERATE[case]
    (tmp_path / "m.xml").write_text(text)
    for args in (("gen", "--mjcf", "m.xml", "--out", "m.h5", *SHORT), ("model", "show", "--mjcf", "m.xml")):
        assert_one_line_error(run_cli(*args, cwd=tmp_path), words)
        assert _leftovers(tmp_path) == []  # no .partial, journal, lock or MUJOCO_LOG.TXT


def test_verify_refuses_to_check_nothing(dof6):
    assert_one_line_error(run_cli("verify", dof6, "--episodes", 0), "episodes")
    assert_one_line_error(run_cli("verify", dof6, "--frames", 0), "frames")


@pytest.mark.parametrize(
    ("variants", "configurations", "words"),
    [("[[]]", 2, ["empty"]), ('[["payload=0.5"], ["payload=1"]]', 2, ["more than", "configurations"])],
    ids=["empty variant", "variants beyond configurations - 1"],
)
def test_scenario_variants_are_checked(tmp_path, variants, configurations, words):
    (tmp_path / "s.toml").write_text(f"[structure]\nconfigurations = {configurations}\nvariants = {variants}\n")
    assert_one_line_error(run_cli("gen", "--scenario", tmp_path / "s.toml", "--out", tmp_path / "x.h5", *SHORT, cwd=tmp_path), *words)
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("case", ["a folder", "a name too long", "a file as folder", "a read-only folder"])
def test_output_paths_that_cannot_be_written_are_one_line(tmp_path, case):
    if case == "a folder":
        out = tmp_path / "dir.h5"
        out.mkdir()
    elif case == "a name too long":
        out = tmp_path / ("x" * 300 + ".h5")
    elif case == "a file as folder":
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "x.h5"
    else:
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only folders")
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o555)
        out = tmp_path / "ro" / "x.h5"
    assert_one_line_error(run_cli("gen", "--out", out, *SHORT, cwd=tmp_path))


def test_two_writers_on_one_output_leave_the_lone_runs_file(tmp_path):
    """The second gen refuses in one line naming the first one's PID (or finds the file done);
    the file is the one a lone run writes."""
    lone = tmp_path / "lone"
    lone.mkdir()
    args = ("gen", "--dof", 6, "--episodes", 4, "--duration", 1.5, "--seed", 3, "--workers", 1, "--out", "d.h5")
    assert run_cli(*args, cwd=lone).returncode == 0
    both = tmp_path / "both"
    both.mkdir()
    command = [sys.executable, "-m", "hybridmech", *map(str, args)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = subprocess.Popen(command, cwd=both, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(1.5)  # the first is past its start-up, into its run
    second = subprocess.run(command, cwd=both, capture_output=True, text=True, env=env, timeout=300)
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert "Traceback" not in err + second.stderr
    if second.returncode:
        assert_one_line_error(second, "another hybridmech gen", f"PID {first.pid}")
        assert "generated" not in second.stdout
    else:
        assert "already complete" in second.stdout
    assert digest(both / "d.h5") == digest(lone / "d.h5")
    assert sorted(p.name for p in both.iterdir()) == ["d.h5"]


def test_an_absurd_episode_count_is_refused_by_the_disk_check_before_any_per_episode_work(tmp_path):
    # 1e8 episodes' task table alone is gigabytes: under a 3 GB address-space cap the refusal must come first
    code = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)); "
        "sys.argv = ['hybridmech', 'gen', '--dof', '6', '--episodes', '100000000', '--out', 'big.h5']; "
        "from hybridmech.cli import main; main()"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert_one_line_error(proc, "needs about", "MB on disk", "--episodes")
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("name", ["x.h5.partial", "x.h5.partial.journal", "x.h5.lock"])
def test_an_out_named_like_gens_working_files_is_refused(tmp_path, name):
    assert_one_line_error(run_cli("gen", "--out", name, *SHORT, cwd=tmp_path), "--out", "working files")
    assert _leftovers(tmp_path) == []
