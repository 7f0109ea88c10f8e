"""The ctypes mirrors of the structs ``fieldbus.h`` shares with the binding (``fieldbus.py``),
checked field by field against the layout the build exports when it loads."""

from __future__ import annotations

import ctypes
import enum

ERROR_SIZE = 200  # as in fieldbus.h

_p = ctypes.c_void_p


class Chunk(ctypes.Structure):
    """fieldbus.h's Chunk, field for field (checked at load: ``layout_mismatch``)."""

    _fields_ = [
        *((name, ctypes.c_int) for name in ("n", "na", "nv", "nM", "nsite", "nbody", "njnt", "ee", "window", "latency", "substeps", "block", "cycles")),
        ("max_speed", ctypes.c_double),
        ("nstate", ctypes.c_int),
        ("models", ctypes.POINTER(_p)),
        ("datas", ctypes.POINTER(_p)),
        ("ff_model", _p),
        ("ff_data", _p),
        ("ff_state", _p),
        ("states", _p),
        ("act", ctypes.POINTER(ctypes.c_int)),
        ("actuator", ctypes.POINTER(ctypes.c_int)),
        *(
            (name, _p)
            for name in (
                "res", "inv_res", "kp", "kd", "limit", "inv_gear", "substep", "ref", "dref", "drop",
                "q_ring", "t_ring", "cmd_ring", "applied", "cycle",
            )
        ),
        *((name, ctypes.c_int) for name in ("check_cycles", "forward_at_sample", "feedforward", "period", "npassive", "nend")),
        *(
            (name, _p)
            for name in (
                "passive_dofs", "end_site", "end_body", "end_anchor", "end_sign", "is_hinge", "m_index", "ddref", "ff_bias", "reduced",
                "time", "q", "qd", "cmd", "applied_log", "qacc", "bias", "passive", "constraint", "actuation",
                "M", "site_xpos", "xanchor", "ee_xmat", "ref_log", "dref_log", "ddref_log",
                "s_site_xpos", "s_xpos", "s_xmat", "s_xaxis", "s_xanchor", "s_bias", "s_passive", "s_M",
            )
        ),
    ]  # fmt: skip


class Stat(ctypes.Structure):
    _fields_ = [("src", _p), ("width", ctypes.c_int), *((name, _p) for name in ("mean", "m2", "min", "max"))]


class Post(ctypes.Structure):
    """fieldbus.h's Post, field for field."""

    _fields_ = [
        *((name, ctypes.c_int) for name in ("n", "block", "cycles", "nv", "na", "nM", "nloop", "ee", "nsite", "window")),
        ("act", _p),
        ("res", _p),
        ("inv_res", _p),
        ("torque_res", ctypes.c_double),
        ("inv_torque_res", ctypes.c_double),
        ("m_index", _p),
        ("loop_sites", _p),
        ("noise", _p),
        ("dt", _p),
        ("drop", _p),
        ("max_gap", ctypes.c_double),
        *(
            (name, _p)
            for name in (
                "time", "q_exact", "tau_exact", "M_sparse", "site_xpos", "ee_xmat",
                "q", "qd", "tau", "M", "ee_pos", "ee_quat", "loop_gap", "dt_out", "dropped", "carry_q", "carry_t",
            )
        ),
        ("ncheck", ctypes.c_int),
        ("check", ctypes.POINTER(_p)),
        ("check_width", ctypes.POINTER(ctypes.c_int)),
        ("nstat", ctypes.c_int),
        ("stats", ctypes.POINTER(Stat)),
    ]  # fmt: skip


class Column(ctypes.Structure):
    _fields_ = [("base", _p), *((name, ctypes.c_longlong) for name in ("episode_stride", "frame_bytes", "offset"))]


class Sink(ctypes.Structure):
    _fields_ = [
        ("fd", ctypes.c_int),
        ("crc32", _p),
        ("crc32_kind", ctypes.c_int),
        ("ncol", ctypes.c_int),
        ("cols", ctypes.POINTER(Column)),
        ("frames_per_episode", ctypes.c_longlong),
    ]


class EpisodeOutcome(enum.IntEnum):
    """``Outcome.status``: how ``hm_episode`` left an episode (fieldbus.c's numbers)."""

    DONE = 0
    DIVERGED = 1  # non-finite state, or faster than checks.max_speed
    MUJOCO_ERROR = 2  # MuJoCo stopped the step: ``Outcome.error``
    FAILED_CHECK = 3  # a logged channel failed a check: ``Outcome.verdict``
    WRITE_FAILED = 4  # a pwrite failed: ``Outcome.errnum``


class Outcome(ctypes.Structure):
    """How ``hm_episode`` left an episode, after its last cycle ``cycle``: ``status`` an
    ``EpisodeOutcome``; for FAILED_CHECK ``verdict`` is c + 1 for a non-finite value in
    ``CompiledPost``'s ``checks[c]``, -1 for a loop gap beyond the limit (``gap`` at ``when``)."""

    _fields_ = [
        *((name, ctypes.c_int) for name in ("status", "cycle", "verdict", "errnum")),
        ("gap", ctypes.c_double),
        ("when", ctypes.c_double),
        ("error", ctypes.c_char * ERROR_SIZE),
    ]


