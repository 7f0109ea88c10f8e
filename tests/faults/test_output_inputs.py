"""Bad values of the output side's options (render, export, pack, report): one line each, before
any work starts, and nothing written. Numbers that are not numbers (NaN), infinite, zero,
negative, out of range or absurdly large; Minari dataset ids that are not ids, or that would
become paths outside the datasets root; an export frame rate that leaves a single frame.

Most cases run the CLI in this process (``tests.helpers.faults.cli``: the same ``main``, no
interpreter start); one of each command runs as a subprocess, as users meet it.
"""

from __future__ import annotations

import shutil

import pytest

from tests.helpers.faults import assert_clean_failure, cli, run, snapshot

CLIP = ["--fps", "10", "--seconds", "0.2", "--width", "32", "--height", "32"]


def _render(data, tmp_path, *changes):
    args = dict(zip(CLIP[::2], CLIP[1::2], strict=True))
    args.update(dict(zip(changes[::2], changes[1::2], strict=True)))
    return ["render", data, "--out", tmp_path / "v.gif", *[x for kv in args.items() for x in kv]]


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        (("--seconds", "nan"), ["--seconds", "positive"]),
        (("--seconds", "inf"), ["--seconds", "positive"]),
        (("--seconds", "-1"), ["--seconds", "positive"]),
        (("--seconds", "0"), ["--seconds", "positive"]),
        (("--fps", "nan"), ["--fps", "positive"]),
        (("--fps", "inf"), ["--fps", "positive"]),
        (("--fps", "-inf"), ["--fps", "positive"]),
        (("--fps", "-30"), ["--fps", "positive"]),
        (("--fps", "0"), ["--fps", "positive"]),
        (("--fps", "0.01"), ["--fps", "too low"]),
        (("--fps", "1e9"), ["--fps", "1000 Hz"]),  # hung for ever: a billion frames a second of log
        (("--fps", "1001"), ["--fps", "1000 Hz"]),
        (("--width", "0"), ["width", "too small"]),
        (("--width", "-640"), ["width", "too small"]),
        (("--height", "100000"), ["height", "too large"]),
        (("--width", "99999999999999999999"), ["width", "too large"]),
        (("--episode", "-1"), ["--episode", "out of range"]),
        (("--episode", "99999999999999999999"), ["--episode", "out of range"]),
    ],
)
def test_render_refuses_bad_numbers(changes, words, tmp_path, small_data):
    before = snapshot(tmp_path)
    assert_clean_failure(cli(*_render(small_data, tmp_path, *changes)), *words)
    assert snapshot(tmp_path) == before


def test_render_bad_numbers_from_a_fresh_process(tmp_path, small_data):
    for changes in (("--seconds", "nan"), ("--fps", "1e12")):
        proc = run(_render(small_data, tmp_path, *changes), tmp_path, timeout=60)  # no hang
        assert_clean_failure(proc, changes[0])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("to", ["lerobot", "minari"])
@pytest.mark.parametrize(
    ("fps", "words"),
    [
        ("nan", ["--fps", "positive"]),
        ("inf", ["--fps", "positive"]),
        ("-inf", ["--fps", "positive"]),
        ("0", ["--fps", "positive"]),
        ("-100", ["--fps", "positive"]),
        ("1e-320", ["divide"]),  # 1 / (cycle × fps) overflows
        ("1e308", ["divide"]),
        ("3", ["divide"]),
        ("2000", ["divide"]),
        ("1", ["single frame", "at least 2"]),  # 1-s episodes: one frame each (Minari: IndexError)
    ],
)
def test_export_refuses_bad_frame_rates(to, fps, words, tmp_path, small_data, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    before = snapshot(tmp_path)
    out = ["--out", tmp_path / "le"] if to == "lerobot" else ["--name", "hybridmech/d-v0"]
    assert_clean_failure(cli("export", small_data, "--to", to, "--fps", fps, *out), *words)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    "name",
    [
        "x..-v0",
        "../../escaped-v0",
        "../escaped-v0",
        "hybridmech/../../escaped-v0",
        "/tmp/escaped-v0",
        "hybridmech//d-v0",
        "hybridmech/.hidden-v0",
        "./d-v0",
        "a/d-v0",  # Minari's namespaces have at least two characters
        "d-v",
        "d",
        "d-v0/",
        "-d-v0",
        "no spaces-v0",
        "x" * 300 + "-v0",  # longer than a file name may be
        "ünïcode-v0",
    ],
)
def test_minari_names_stay_ids_inside_the_root(name, tmp_path, small_data, monkeypatch):
    """Each a one-line error (``x..-v0`` and ``a/d-v0`` were tracebacks; ``../../escaped-v0``
    wrote a dataset two folders above the root), and nothing anywhere under tmp_path."""
    root = tmp_path / "deep" / "er" / "root"
    root.mkdir(parents=True)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    before = snapshot(tmp_path)
    assert_clean_failure(cli("export", small_data, "--to", "minari", "--name", name), "not a minari dataset id")
    assert snapshot(tmp_path) == before


def test_minari_name_and_fps_from_a_fresh_process(tmp_path, small_data):
    root = tmp_path / "a" / "root"
    root.mkdir(parents=True)
    before = snapshot(tmp_path)
    assert_clean_failure(run(["export", small_data, "--to", "minari", "--out", root, "--name", "../../escaped-v0"], tmp_path), "minari dataset id")
    assert_clean_failure(run(["export", small_data, "--to", "minari", "--out", root, "--fps", "1"], tmp_path), "single frame")
    assert snapshot(tmp_path) == before


def test_minari_namespace_that_links_outside_the_root(tmp_path, small_data):
    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (root / "hybridmech").symlink_to(outside)
    before = snapshot(tmp_path)
    assert_clean_failure(cli("export", small_data, "--to", "minari", "--out", root, "--name", "hybridmech/d-v0"), "outside the datasets root")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--level", "-1"], ["level", "0"]),
        (["--level", "10"], ["level", "9"]),
        (["--level", "99999999999999999999"], ["level"]),
        (["--level", "nan"], ["--level"]),
        (["--level", "3", "--compression", "lzf"], ["gzip only"]),
        (["--compression", "zstd"], ["compression", "gzip"]),
    ],
)
def test_pack_refuses_bad_levels(args, words, tmp_path, small_data):
    shutil.copy(small_data, tmp_path / "d.h5")
    before = snapshot(tmp_path)
    assert_clean_failure(cli("pack", tmp_path / "d.h5", *args), *words)
    assert snapshot(tmp_path) == before


def test_report_and_pack_outputs_that_are_not_files(tmp_path, small_data):
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "metrics.json").write_text("{}")
    before = snapshot(tmp_path)
    assert_clean_failure(run(["report", "src", "--out", "src"], tmp_path), "folder")
    assert_clean_failure(run(["pack", small_data, "--out", tmp_path / "x.h5.partial"], tmp_path), ".partial")
    assert snapshot(tmp_path) == before
