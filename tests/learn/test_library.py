"""docs/library.md: the library's end-to-end example (build, generate, open, train, evaluate,
predict) runs as written."""

import os
import re

from tests.helpers.cli import ROOT


def test_the_library_walkthrough_runs(tmp_path, capsys, monkeypatch):
    text = (ROOT / "docs" / "library.md").read_text()
    code = re.search(r"<!-- example: library -->\n```python\n(.*?)```", text, re.S)[1]
    monkeypatch.chdir(tmp_path)  # its data/ and runs/ land here
    os.makedirs("data")
    exec(compile(code, "library.md", "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("6 joints, 1 loop(s), mobility")
    best, test = (float(w) for w in re.findall(r"([0-9.]+) mm", lines[1]))
    assert 0 < best < 50 and 0 < test < 50
    assert lines[2].startswith("predicted (10, 6)")
