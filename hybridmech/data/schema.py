"""The file format's constants, its layout record and its checksums (docs/format.md)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import h5py
import numpy as np

FORMAT = "hybridmech.dataset"
FORMAT_VERSION = 1  # the major version: readers refuse any other
# the minor version: additions a reader of an earlier minor can ignore (root attribute
# ``format_minor``, absent in files of minor 0). 1: the reference channels q_ref, qd_ref, qdd_ref
FORMAT_MINOR = 1
STATUS = {"pending": 0, "ok": 1, "diverged": 2}
REASON_BYTES = 240
FAMILY_BYTES = 32
REQUIRED_ATTRS = ("format", "format_version", "frames_per_episode", "cycle_s", "joint_names", "actuated", "loops", "scenario")
# the user's namespace: attributes named ``user.*`` (on any group or dataset) and the ``/user``
# group hold annotations; they are outside the metadata digest and the structural checks
USER_PREFIX = "user."
USER_GROUP = "user"


@dataclass(frozen=True)
class Layout:
    """Where every channel's bytes live in a created file."""

    frames_per_episode: int
    episodes: int
    offsets: dict[str, int]  # dataset -> byte offset of its contiguous storage
    frame_bytes: dict[str, int]  # channel -> bytes per frame
    dtypes: dict[str, str]


def metadata_digest(handle: h5py.File) -> bytes:
    """SHA-256 over every group, attribute and dataset of the file in name order: names, shapes,
    dtypes and values, except the bulk contents of ``/data`` (their shapes and storage places
    count; their bytes have ``/checksums/data``), ``/checksums/meta`` itself, ``/complete`` and
    the user's namespace (``user.*`` attributes, the ``/user`` group). Reading everything also
    makes h5py parse every object header now, so damage surfaces when the file is opened rather
    than in the middle of a command."""
    h = hashlib.sha256()

    def feed(*parts):
        for part in parts:
            b = part if isinstance(part, bytes) else str(part).encode()
            h.update(len(b).to_bytes(8, "little") + b)

    def value(v) -> bytes:
        if isinstance(v, str):
            return v.encode()
        if isinstance(v, bytes):
            return v
        v = np.asarray(v)
        return repr(v.tolist()).encode() if v.dtype.kind == "O" else v.dtype.str.encode() + v.tobytes()

    def attrs(obj):
        for key in sorted(k for k in obj.attrs if not k.startswith(USER_PREFIX)):
            feed("A", key, value(obj.attrs[key]))

    def walk(group, path):
        attrs(group)
        for name in sorted(group):
            if path == "" and name == USER_GROUP:
                continue
            obj, where = group[name], f"{path}/{name}"
            if isinstance(obj, h5py.Group):
                feed("G", where)
                walk(obj, where)
                continue
            feed("D", where, obj.shape, obj.dtype.str)
            attrs(obj)
            if where.startswith("/data/"):
                feed(obj.id.get_offset(), obj.id.get_storage_size())
            elif where not in ("/complete", "/checksums/meta"):
                feed(value(obj[()]))

    walk(handle, "")
    return h.digest()


def h5_reason(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:160] if text else type(exc).__name__
