"""The resume journal beside ``OUT.partial``: a header line naming the run, then one line per
finished chunk. A kill leaves whole lines or a cut last one, which is simply redone."""

from __future__ import annotations

import json
import os
from pathlib import Path

JOURNAL_VERSION = 2  # 2: statistics as one base64 blob per episode (workers.jsonable); a journal of another version is another run's


def write_header(path: Path, header: dict) -> None:
    """Start the journal (synced: the partial file it describes exists from now on)."""
    with open(path, "w") as f:
        f.write(json.dumps({"journal": JOURNAL_VERSION, **header}) + "\n")
        f.flush()
        os.fsync(f.fileno())


def header(path: Path) -> dict:
    return json.loads(path.read_text().splitlines()[0])


def read(path: Path, fingerprint: str, sizes: list[int]) -> dict[int, list[dict]] | None:
    """Finished chunks of the run with ``fingerprint`` cut into chunks of ``sizes``; None if the
    journal is another run's."""
    lines = path.read_text().splitlines()
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError:
        return None
    if header.get("journal") != JOURNAL_VERSION or header.get("fingerprint") != fingerprint or header.get("chunks") != sizes:
        return None
    done = {}
    for line in lines[1:]:
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill: that chunk is simply redone
            continue
        done[int(entry["chunk"])] = entry["results"]
    return done


def append(path: Path, entry: dict) -> None:
    with open(path, "a") as f:  # one write() per line: a kill leaves whole lines or a cut last one
        f.write(json.dumps(entry) + "\n")
