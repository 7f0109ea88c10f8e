"""The dataset's feature schema: every per-frame channel, its shape, unit and meaning.

One table serves the simulator (what it logs), the HDF5 writer (what it stores and describes
in the file) and ``docs/format.md``. Shapes use J (joints), A (actuators), L (loops).
All channels of one frame describe the same instant: the state at the start of the cycle,
the forces and accelerations MuJoCo computes at that state, the command applied during it, and
the reference motion the cycle's controller computed its command from.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Channel:
    name: str
    shape: tuple[str, ...]  # per-frame shape, in symbols
    unit: str
    description: str


CHANNELS: tuple[Channel, ...] = (
    Channel("time", (), "s", "real sample timestamp of the cycle (nominal cycle plus jitter, accumulated)"),
    Channel("dt", (), "s", "duration of this cycle: the physics integrates this long before the next sample (jittered)"),
    Channel("q", ("J",), "rad|m", "measured joint position: exact position quantized to the encoder resolution"),
    Channel("qd", ("J",), "rad/s|m/s", "measured joint velocity: difference of quantized positions over the drive's window, by timestamps"),
    Channel("tau", ("J",), "N·m|N", "measured joint torque: torque sensor (noise, then resolution); 0 on passive joints (no sensor)"),
    Channel("q_exact", ("J",), "rad|m", "exact joint position (MuJoCo qpos)"),
    Channel("qd_exact", ("J",), "rad/s|m/s", "exact joint velocity (qvel)"),
    Channel("qdd_exact", ("J",), "rad/s²|m/s²", "exact joint acceleration (qacc) at this state"),
    Channel("tau_exact", ("J",), "N·m|N", "exact actuator torque on each joint (qfrc_actuator)"),
    Channel("ctrl_cmd", ("A",), "N·m|N", "command the controller computed this cycle (sent on the bus)"),
    Channel("ctrl_applied", ("A",), "N·m|N", "command the drive applied this cycle (after latency, drops, limits)"),
    Channel("qfrc_bias", ("J",), "N·m|N", "Coriolis, centrifugal and gravity forces c(q, q̇)"),
    Channel("qfrc_passive", ("J",), "N·m|N", "passive forces (joint damping, springs)"),
    Channel("qfrc_constraint", ("J",), "N·m|N", "constraint forces: loop closures, joint limits, friction loss"),
    Channel("M", ("J", "J"), "kg·m²|kg", "joint-space mass matrix M(q), dense"),
    Channel("ee_pos", (3,), "m", "end-effector site position, world frame"),
    Channel("ee_quat", (4,), "1", "end-effector site orientation, unit quaternion (w, x, y, z)"),
    Channel("joint_pos", ("J", 3), "m", "world position of every joint's anchor"),
    Channel("loop_gap", ("L",), "m", "distance between the two sites of each loop closure"),
    Channel("dropped", (), "bool", "the command frame of this cycle was dropped; the drive held its last command"),
    # the reference motion as the controller read it in the cycle that computed this frame's ctrl_cmd
    # (format minor 1: files written before have none of these three)
    Channel("q_ref", ("A",), "rad|m", "reference position of each actuated joint the controller tracked this cycle (θ_ref of ctrl_cmd)"),
    Channel("qd_ref", ("A",), "rad/s|m/s", "reference velocity of each actuated joint the controller tracked this cycle (θ̇_ref of ctrl_cmd)"),
    Channel(
        "qdd_ref", ("A",), "rad/s²|m/s²", "reference acceleration of each actuated joint this cycle (θ̈_ref of the inverse-dynamics feed-forward)"
    ),
)
# the channels added by format minor 1; a file without them is read for everything else
REFERENCE_CHANNELS = ("q_ref", "qd_ref", "qdd_ref")
BY_NAME = {c.name: c for c in CHANNELS}


def frame_shape(channel: Channel, *, joints: int, actuators: int, loops: int) -> tuple[int, ...]:
    sizes = {"J": joints, "A": actuators, "L": loops}
    return tuple(sizes.get(s, s) for s in channel.shape)


def dtype(channel: str) -> np.dtype:
    """The stored type of a channel: a byte for the ``dropped`` flag, float64 for every other."""
    return np.dtype("u1") if channel == "dropped" else np.dtype("<f8")


def frame_bytes(mechanism) -> int:
    """Bytes of one logged frame of ``mechanism``, every channel."""
    sizes = {"joints": mechanism.model.njnt, "actuators": len(mechanism.actuated_dofs), "loops": len(mechanism.loops)}
    return sum(int(np.prod(frame_shape(c, **sizes), dtype=np.int64)) * dtype(c.name).itemsize for c in CHANNELS)
