"""Where the shipped data folders live, installed or in a checkout, and how much memory the
machine has free.

The wheel carries ``models_xml/``, ``generators/``, ``training/`` and ``benchmarks/`` inside the
package; an editable install (or a plain checkout) finds them at the repository root.
"""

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
