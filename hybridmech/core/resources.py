"""Where the shipped data folders live, installed or in a checkout, how much memory the machine
has free, and how the process keeps what it frees.

The wheel carries ``models_xml/``, ``generators/``, ``training/`` and ``benchmarks/`` inside the
package; an editable install (or a plain checkout) finds them at the repository root.
"""

import ctypes
import functools
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parents[1]  # hybridmech/


def data_dir(name: str) -> Path:
    """The shipped folder ``name`` (e.g. ``"models_xml"``)."""
    for candidate in (_PACKAGE / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"hybridmech data folder {name!r} is missing from the installation")


def named_file(folder: str, name_or_path: str, suffix: str) -> Path:
    """Resolve ``name_or_path`` as a path, or as the name of a file shipped in ``folder``."""
    from hybridmech.core.errors import UserError

    path = Path(name_or_path)
    if path.suffix == suffix or path.exists():
        if not path.is_file():
            raise UserError(f"{name_or_path}: no such file")
        return path
    shipped = data_dir(folder)
    candidate = shipped / f"{name_or_path}{suffix}"
    if candidate.is_file():
        return candidate
    names = sorted(p.stem for p in shipped.glob(f"*{suffix}"))
    raise UserError(f"unknown {folder.rstrip('s')} {name_or_path!r}; choose one of: {', '.join(names)}, or give a path")


def available_memory() -> int | None:
    """Bytes of memory available to new work (Linux ``MemAvailable``), None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


KEPT_BLOCK = 32 << 20  # glibc's largest mmap threshold: blocks up to this come from the heap ...
KEPT_FREE = 256 << 20  # ... and up to this much freed heap stays with the process


@functools.cache
def keep_freed_memory() -> bool:
    """Have glibc serve blocks of up to 32 MB from the heap and keep up to 256 MB of freed heap,
    instead of mapping each large block afresh and handing freed memory back to the kernel. The
    in-memory data path allocates a new ~16 MB chunk of batches every few steps; with glibc's
    dynamic thresholds those chunks come from fresh pages, faulted in one by one, a cost a small
    model's step feels (the loader probe reports page faults per step). Process-wide, once; False
    where the C library has no ``mallopt`` (not glibc)."""
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, KEPT_BLOCK)) and bool(mallopt(M_TRIM_THRESHOLD, KEPT_FREE))
