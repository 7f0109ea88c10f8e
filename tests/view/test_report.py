"""``hybridmech report``: a self-contained page, opened in a real headless Chromium."""

import html
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from tests.helpers.cli import assert_one_line_error, run_cli

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed: run tools/install-test-deps.sh (CI does)")

# Appended to a copy of the page: once everything has loaded, it writes what the browser made of
# the page into the DOM, which --dump-dom then prints.
CHECK = """<script>
window.addEventListener("load", () => {
  const out = document.createElement("pre");
  out.id = "page-check";
  out.textContent = JSON.stringify({
    images: [...document.images].map(i => i.complete && i.naturalWidth > 0),
    tables: document.querySelectorAll("table").length,
    cells: document.querySelectorAll("td").length,
  });
  document.body.appendChild(out);
});
</script>"""


def chromium(tmp_path, *args):
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
    ]
    proc = subprocess.run(
        [CHROMIUM, *flags, f"--user-data-dir={tmp_path / 'chromium'}", *map(str, args)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.fixture
def run_dir(tmp_path, small_data):
    """What a training run leaves behind: metrics, a per-epoch log, a plot, its config; and a
    benchmark-style markdown table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"data": str(small_data), "model": "constant-velocity"}))
    (run / "metrics.json").write_text(json.dumps({"ee_rmse_mm": {"test": 3.21, "val": 3.05}, "by_step": list(np.linspace(0.5, 7, 14))}))
    (run / "metrics.jsonl").write_text('{"epoch": 1, "loss": 0.5}\n{"epoch": 2, "loss": 0.25}\n')
    (run / "results.md").write_text("# Ablation\n\nErrors in mm.\n\n| model | H=10 |\n|---|---:|\n| zero-velocity | 12.1 |\n| full | 2.3 |\n")
    fig, ax = plt.subplots(figsize=(3, 2), dpi=60)
    ax.plot([1, 2, 3], [3, 1, 2])
    fig.savefig(run / "eval" / "error_vs_horizon.png")
    plt.close(fig)
    return run


@needs_chromium
def test_report_opens_in_headless_chromium(run_dir, tmp_path):
    page = tmp_path / "report.html"
    proc = run_cli("report", run_dir, "--out", page)
    assert proc.returncode == 0, proc.stderr
    assert "4 tables, 2 images" in proc.stdout, proc.stdout
    text = page.read_text()
    assert "http://" not in text and "https://" not in text and "src='data:image/gif;base64," in text  # nothing to fetch

    shot = tmp_path / "shot.png"
    chromium(tmp_path, f"--screenshot={shot}", "--window-size=1200,2000", page.as_uri())
    pixels = np.asarray(Image.open(shot).convert("L"), float)
    assert pixels.shape == (2000, 1200) and pixels.std() > 10  # something was drawn, not a blank page

    probe = tmp_path / "probe.html"
    probe.write_text(text.replace("</body>", CHECK + "</body>"))
    dom = chromium(tmp_path, "--dump-dom", "--virtual-time-budget=10000", probe.as_uri())
    found = json.loads(html.unescape(re.search(r'<pre id="page-check">(.*?)</pre>', dom, re.S).group(1)))
    assert found["images"] == [True, True], found  # the replay GIF and the plot decoded, none broken
    assert found["tables"] == 4 and found["cells"] >= 12, found
    for word in ["ee_rmse_mm", "zero-velocity", "Ablation", "loss", "error_vs_horizon.png", "replay"]:
        assert word in dom


def test_bench_dir_without_data_gets_a_page_without_clip(run_dir, tmp_path):
    (run_dir / "config.json").unlink()  # a benchmark directory names no dataset
    page = tmp_path / "bench.html"
    proc = run_cli("report", run_dir, "--out", page)
    assert proc.returncode == 0, proc.stderr
    assert "clip: none" in proc.stdout and "give --data" in page.read_text()


def test_bad_input_is_one_line(tmp_path, run_dir):
    assert_one_line_error(run_cli("report", tmp_path / "nope", "--out", tmp_path / "r.html"), "no such run")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(run_cli("report", tmp_path / "empty", "--out", tmp_path / "r.html"), "nothing to report")
    assert_one_line_error(run_cli("report", run_dir, "--out", tmp_path / "no" / "r.html"), "does not exist")
    assert_one_line_error(run_cli("report", run_dir, "--out", tmp_path / "r.html", "--data", tmp_path / "none.h5"), "no such dataset")
