"""Output for scripts and logs, on a real small dataset made by the real CLI: ``--json`` on gen,
info and verify is one JSON object on stdout (progress on stderr), and every long command prints
progress lines where its stderr is a pipe."""

import json
import os
import shutil

import pytest

from tests.helpers.cli import run_cli
from tests.helpers.gen import SMALL, small_toml

# every progress callback prints a line (the default is one every 5 s: a small run prints none)
PIPE = {**os.environ, "HYBRIDMECH_PROGRESS_EVERY_S": "0"}


def progress_lines(proc, label: str) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.startswith(label)]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """``gen --json`` under a pipe: (the finished dataset, the CompletedProcess)."""
    folder = tmp_path_factory.mktemp("script")
    out = folder / "small.h5"
    proc = run_cli("gen", "--dof", 6, "--scenario", small_toml(folder / "s.toml"), "--workers", 1, "--out", out, "--json", env=PIPE)
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_gen_json_is_the_summary_and_progress_stays_on_stderr(made):
    out, proc = made
    assert len(proc.stdout.strip().splitlines()) == 1, proc.stdout  # one object, nothing else on stdout
    summary = json.loads(proc.stdout)
    assert summary["out"] == str(out) and summary["already_complete"] is False
    assert summary["episodes"] + summary["diverged"] == SMALL["episodes"]
    assert summary["frames"] == summary["episodes"] * 2000 and summary["rate_hz"] == 1000
    assert summary["bytes"] == out.stat().st_size and summary["packed"] is None
    assert progress_lines(proc, "gen: episodes"), proc.stderr
    again = run_cli("gen", "--dof", 6, "--scenario", out.parent / "s.toml", "--workers", 1, "--out", out, "--json", "--pack")
    assert again.returncode == 0, again.stderr
    rerun = json.loads(again.stdout)  # the pack's result joins the summary instead of printing a line
    assert rerun["already_complete"] is True and rerun["packed"]["already_packed"] is False
    assert rerun["packed"]["bytes_after"] == out.stat().st_size


def test_info_json(made):
    out, _ = made
    proc = run_cli("info", out, "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["file"] == str(out) and d["mechanism"] == "dof6"
    assert [j["name"] for j in d["joints"]][:2] == ["base_yaw", "shoulder"]
    assert sum(d["composition"][s]["episodes"] for s in ("train", "val", "test")) == sum(c["episodes"] for c in d["configurations"])
    assert {s["channel"] for s in d["signals"]} == {"q", "qd", "tau"}
    assert "q" in {c["name"] for c in d["schema"]}
    table = run_cli("info", out)  # the tables show the same description
    assert f"{d['signals'][0]['mean']:.2f}" in table.stdout and d["configurations"][1]["id"] in table.stdout


def test_verify_json_and_its_progress_lines(made):
    out, _ = made
    proc = run_cli("verify", out, "--episodes", 2, "--frames", 5, "--json", env=PIPE)
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["passed"] is True and d["checksums"] > 0
    assert all(c["passed"] for c in d["checks"])
    informational = [c for c in d["checks"] if c["informational"]]
    assert informational and all(c["limit"] is None for c in informational)  # an unbounded limit is null, not Infinity
    assert progress_lines(proc, "checksums: channels") and progress_lines(proc, "verify: episodes 2/2"), proc.stderr


def test_pack_and_export_print_progress_under_a_pipe(made, tmp_path):
    data = tmp_path / "copy.h5"
    shutil.copy(made[0], data)
    pack = run_cli("pack", data, "--out", tmp_path / "packed.h5", env=PIPE)
    assert pack.returncode == 0, pack.stderr
    assert progress_lines(pack, "pack: channels"), pack.stderr
    export = run_cli("export", data, "--to", "lerobot", "--out", tmp_path / "lerobot", env=PIPE)
    assert export.returncode == 0, export.stderr
    lines = progress_lines(export, "export: episodes")
    assert lines and "elapsed" in lines[-1], export.stderr


def test_render_prints_progress_under_a_pipe(made, tmp_path):
    proc = run_cli("render", made[0], "--out", tmp_path / "r.gif", "--seconds", 0.3, "--fps", 10, "--width", 64, "--height", 48, env=PIPE)
    assert proc.returncode == 0, proc.stderr
    assert progress_lines(proc, "render: frames 4/4"), proc.stderr


def test_no_progress_line_within_the_interval(made):
    """Rate-limited: a run shorter than the interval prints only its result."""
    proc = run_cli("verify", made[0], "--episodes", 1, "--frames", 2, env={**os.environ, "HYBRIDMECH_PROGRESS_EVERY_S": "600"})
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
