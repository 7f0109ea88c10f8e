"""One self-contained HTML page for a training run or a benchmark directory.

It gathers what the run or suite wrote — JSON (and JSONL) metrics as tables, markdown tables,
PNG/JPG/SVG plots — and a short replay GIF of a test episode (with the run's predictions when
the run can be loaded). Every image is embedded as a base64 ``data:`` URI and the style is
inline, so the page opens from a file or an e-mail attachment with no server and no network.
"""

from __future__ import annotations

import base64
import html
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from hybridmech import __version__
from hybridmech.core import interrupt
from hybridmech.core.errors import UserError
from hybridmech.core.lock import exclusive

IMAGES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif", ".svg": "image/svg+xml"}
MAX_DEPTH = 2  # a run's own files and its eval/plot subfolders, not whole trees
MAX_LIST = 12  # numbers of a list shown inline before it is elided
MAX_JSONL_ROWS = 20  # last epochs of a per-epoch log
CLIP = {"fps": 10, "seconds": 4.0, "width": 480, "height": 360}  # a few hundred kB as GIF

CSS = """
body{font:15px/1.45 system-ui,sans-serif;margin:2em auto;max-width:1100px;padding:0 1em;color:#222}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
.meta,.note,figcaption{color:#666;font-size:.9em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-variant-numeric:tabular-nums}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top} th{background:#f3f3f3}
figure{display:inline-block;margin:.5em 1em 1em 0;vertical-align:top} img{max-width:100%;border:1px solid #eee}
"""


@dataclass
class Report:
    """What ``build_report`` wrote."""

    path: Path
    tables: int = 0
    images: int = 0
    clip: str = ""  # what the clip shows, or why there is none
    bytes: int = 0
    sources: list[str] = field(default_factory=list)


def build_report(src: Path, out: Path, *, data: Path | None = None, on_progress=None) -> Report:
    """Write the report of run or benchmark directory ``src`` to ``out``."""
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise UserError(f"{src}: no such run or benchmark directory; give a directory written by hybridmech train, eval or bench")
    _check_writable(out)
    with exclusive(out, "report"):  # one writer per page, before its partial file is made
        return _build(src, out, data, on_progress)


def _build(src: Path, out: Path, data: Path | None, on_progress) -> Report:
    # results before the configuration that produced them; a run's own files before its subfolders'
    files = sorted((p for p in src.rglob("*") if _wanted(p, src)), key=lambda p: (p.name == "config.json", len(p.relative_to(src).parts), str(p)))
    tables = [p for p in files if p.suffix in (".json", ".jsonl", ".md")]
    images = [p for p in files if p.suffix.lower() in IMAGES and p.resolve() != out.resolve()]
    data = data if data is not None else _data_from_config(src)
    if not tables and not images and data is None:
        raise UserError(f"{src}: nothing to report (no .json, .md or image files); run hybridmech train/eval/bench into it first, or give `data`")
    report = Report(out, sources=[str(p.relative_to(src)) for p in tables + images])
    body = [
        f"<h1>{_e(src.resolve().name)}</h1>",
        f"<p class='meta'>{_e(str(src))} · hybridmech {__version__} · {time.strftime('%Y-%m-%d %H:%M')}</p>",
    ]
    clip_html, report.clip = _clip(src, data, on_progress)
    if clip_html:
        body.append(clip_html)
        report.images += 1
    for p in tables:
        section, n = _table_section(p, src)
        body.append(section)
        report.tables += n
    if images:
        body.append("<h2>plots</h2>")
        body += [_figure(p.read_bytes(), IMAGES[p.suffix.lower()], str(p.relative_to(src))) for p in images]
        report.images += len(images)
    page = f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{_e(src.resolve().name)} · hybridmech report</title><style>{CSS}</style></head><body>\n{chr(10).join(body)}\n</body></html>\n"
    tmp = out.with_name(f".{out.name}.partial")
    try:
        tmp.write_text(page, encoding="utf-8")
        interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError(f"{out}: cannot write ({exc.strerror or exc}); choose another `out`") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    report.bytes = out.stat().st_size
    return report


def _wanted(p: Path, src: Path) -> bool:
    rel = p.relative_to(src)
    return (
        p.is_file()
        and len(rel.parts) <= MAX_DEPTH
        and not any(part.startswith(".") for part in rel.parts)
        and (p.suffix in (".json", ".jsonl", ".md") or p.suffix.lower() in IMAGES)
    )


def _check_writable(out: Path) -> None:
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise UserError(f"{out} is a folder; give a file name such as {out / 'report.html'}")
    if not parent.is_dir():
        raise UserError(f"{out}: folder {parent} does not exist; create it or choose another `out`")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise UserError(f"{out}: not writable; choose another `out`")


def _named_data(src: Path) -> list[str]:
    """The dataset(s) a run names in ``config.json`` (key ``data``: a path or a list of paths)."""
    try:
        names = json.loads((src / "config.json").read_text()).get("data")
    except (OSError, ValueError, AttributeError):
        return []
    names = [names] if isinstance(names, str) else names if isinstance(names, list) else []
    return [n for n in names if isinstance(n, str)]


def _data_from_config(src: Path) -> Path | None:
    """The first named dataset that exists, relative to where train ran, the run, or its parent."""
    for name in _named_data(src):
        for candidate in (Path(name), src / name, src.parent / name):
            if candidate.is_file():
                return candidate
    return None


# ---------------------------------------------------------------------------------------------
# the clip


def _clip(src: Path, data: Path | None, on_progress) -> tuple[str, str]:
    """The replay GIF section and a one-line account of it."""
    from hybridmech.data import open_dataset
    from hybridmech.view.video import load_run_predictor, replay

    if data is None:
        named = _named_data(src)
        why = f"dataset {', '.join(named)} named in config.json not found" if named else "the directory names no dataset (config.json key data)"
        return f"<h2>replay</h2><p class='note'>no clip: {_e(why)}; give --data DATA</p>", f"none ({why}; give --data DATA)"
    predictor, why = None, ""
    if (src / "config.json").is_file() and (any(src.glob("*.pt")) or any(src.glob("*/*.pt"))):  # a run with checkpoints
        try:
            predictor = load_run_predictor(src)
        except UserError as exc:  # a report still helps without the overlay; say why it is missing
            why = f" (no prediction overlay: {exc})"
    with open_dataset(data) as ds, tempfile.TemporaryDirectory() as tmp:
        test = ds.split("test").nonzero()[0]
        row = int(test[0]) if len(test) else 0
        try:
            clip = replay(ds, row, Path(tmp) / "clip.gif", predictor=predictor, on_progress=on_progress, **CLIP)
        except UserError as exc:  # e.g. a run trained on another mechanism: still show the motion
            if predictor is None:
                raise
            predictor, why = None, f" (no prediction overlay: {exc})"
            clip = replay(ds, row, Path(tmp) / "clip.gif", on_progress=on_progress, **CLIP)
        gif = clip.path.read_bytes()
    what = f"episode {row} of {data}" + (" with the run's predictions" if predictor is not None and clip.errors_mm else "") + why
    if clip.episode and clip.episode["windows"]:
        e = clip.episode
        what += (
            f"; end-effector error of the episode (configuration {e['config']}, its own kinematics, all {e['windows']} windows, as eval computes it):"
            f" mean {e['ee_mae_mm']:.3f} mm, RMSE {e['ee_rmse_mm']:.3f} mm"
        )
    elif clip.errors_mm:
        what += f"; mean end-effector error over the clip {sum(clip.errors_mm) / len(clip.errors_mm):.1f} mm"
    return "<h2>replay</h2>" + _figure(gif, "image/gif", what), what


# ---------------------------------------------------------------------------------------------
# tables


def _table_section(p: Path, src: Path) -> tuple[str, int]:
    """An h2 per file and the tables it holds."""
    title = f"<h2>{_e(str(p.relative_to(src)))}</h2>"
    try:
        text = p.read_text(encoding="utf-8")
        if p.suffix == ".md":
            page, count = _markdown(text)
            return title + page, count
        if p.suffix == ".jsonl":
            rows = [json.loads(line) for line in text.splitlines() if line.strip()]
            note = f"<p class='note'>last {MAX_JSONL_ROWS} of {len(rows)} rows</p>" if len(rows) > MAX_JSONL_ROWS else ""
            return title + note + _json_table(rows[-MAX_JSONL_ROWS:]), 1
        return title + _json_table(json.loads(text)), 1
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return title + f"<p class='note'>unreadable: {_e(str(exc).splitlines()[0])}</p>", 0


def _json_table(value) -> str:
    """Records → one row each; a dict of records → a matrix; anything else → key/value rows."""
    if isinstance(value, list) and value and all(isinstance(r, dict) for r in value):
        return _grid(None, [_flatten(r) for r in value])
    if isinstance(value, dict) and value and all(isinstance(v, dict) for v in value.values()):
        rows = {k: _flatten(v) for k, v in value.items()}
        return _grid(list(rows), list(rows.values()))
    flat = _flatten(value if isinstance(value, dict) else {"value": value})
    return (
        "<table><tr><th>key</th><th>value</th></tr>" + "".join(f"<tr><td>{_e(k)}</td><td>{_cell(v)}</td></tr>" for k, v in flat.items()) + "</table>"
    )


def _grid(names, rows: list[dict]) -> str:
    columns = list(dict.fromkeys(k for r in rows for k in r))
    head = ("<th></th>" if names else "") + "".join(f"<th>{_e(c)}</th>" for c in columns)
    body = "".join(
        "<tr>" + (f"<th>{_e(names[i])}</th>" if names else "") + "".join(f"<td>{_cell(r.get(c, ''))}</td>" for c in columns) + "</tr>"
        for i, r in enumerate(rows)
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _flatten(value: dict, prefix: str = "") -> dict:
    flat = {}
    for k, v in value.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(_flatten(v, key + "."))
        else:
            flat[key] = v
    return flat


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        shown = ", ".join(_cell(x) for x in v[:MAX_LIST])
        return f"[{shown}{', …' if len(v) > MAX_LIST else ''}]" + (f" ({len(v)} values)" if len(v) > MAX_LIST else "")
    return _e(str(v))


def _markdown(text: str) -> tuple[str, int]:
    """Enough markdown for what bench writes: headings, pipe tables, paragraphs; and the
    number of tables."""
    out, table, para, count = [], [], [], [0]

    def flush():
        if table:
            cells = [[c.strip() for c in row.strip().strip("|").split("|")] for row in table if not set(row.replace("|", "").strip()) <= set("-: ")]
            head, *rest = cells
            out.append(
                "<table><tr>"
                + "".join(f"<th>{_e(c)}</th>" for c in head)
                + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>" for r in rest)
                + "</table>"
            )
            table.clear()
            count[0] += 1
        if para:
            out.append(f"<p>{_e(' '.join(para))}</p>")
            para.clear()

    for line in text.splitlines():
        if line.lstrip().startswith("|"):
            if para:
                flush()
            table.append(line)
            continue
        flush()
        if line.startswith("#"):
            level = min(6, len(line) - len(line.lstrip("#")) + 2)  # the file's h1 sits under the page's h2
            out.append(f"<h{level}>{_e(line.lstrip('#').strip())}</h{level}>")
        elif line.strip():
            para.append(line.strip())
    flush()
    return "\n".join(out), count[0]


def _figure(raw: bytes, mime: str, caption: str) -> str:
    uri = f"data:{mime};base64,{base64.b64encode(raw).decode()}"
    return f"<figure><img src='{uri}' alt='{_e(caption)}'><figcaption>{_e(caption)}</figcaption></figure>"


def _e(text: str) -> str:
    return html.escape(text, quote=True)
