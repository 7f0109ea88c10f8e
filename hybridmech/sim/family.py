"""The built-in mechanism family: a Python description beside each ``models_xml/dofN.xml``.

The XML holds the geometry, joints, loops and motors; this file holds what the XML cannot say:
what each joint and link is for, the nominal link lengths (the handles of ``link:`` perturbations)
and the documented mobility, which the tests check against the one computed from the loop
Jacobian. Which joints are actuated and which loop a joint belongs to are read off the compiled
model (``mechanism.py``), so they cannot drift from the XML.
"""

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Link:
    """A straight link: the part of ``body`` on the positive side of ``axis`` (body frame).

    Changing its length moves every child body, site and geom end point on that side along
    ``axis``; geometry behind the joint (``p·axis ≤ 0``) belongs to other links and stays.
    """

    name: str
    body: str
    axis: tuple[float, float, float]
    length: float  # nominal, metres
    description: str = ""


@dataclass(frozen=True)
class MechanismInfo:
    dof: int
    title: str
    mobility: int  # documented number of independent coordinates
    joints: dict[str, str]  # joint name -> what it does
    links: tuple[Link, ...] = field(default=())

    @property
    def xml_name(self) -> str:
        return f"dof{self.dof}.xml"


def _unit(x: float, y: float, z: float) -> tuple[float, float, float]:
    norm = math.sqrt(x * x + y * y + z * z)
    return (x / norm, y / norm, z / norm)


X, Z = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)

_ARM_JOINTS = {
    "base_yaw": "turns the whole arm about the vertical axis",
    "shoulder": "swings the upper arm (parallelogram input 1)",
    "elbow_p": "elbow between upper arm and forearm, driven through the parallelogram",
    "crank": "swings the crank that drives the forearm (parallelogram input 2)",
    "coupler_p": "joint between crank and coupler",
}
_ARM_LINKS = (
    Link("upper_arm", "upper_arm", Z, 0.5, "shoulder to elbow; a side of the parallelogram"),
    Link("forearm_rear", "forearm", (-1.0, 0.0, 0.0), 0.15, "elbow to the coupler pin"),
    Link("forearm", "forearm", X, 0.6, "elbow to wrist"),
    Link("crank", "crank", (-1.0, 0.0, 0.0), 0.15, "shoulder to the coupler pin"),
    Link("coupler", "coupler", Z, 0.5, "crank to forearm; the side opposite the upper arm"),
)
_FOUR_BAR_JOINTS = {
    "wrist_drive": "turns the wrist crank (four-bar input)",
    "wrist_link_p": "joint between wrist crank and wrist link",
    "wrist_pitch_p": "wrist pitch, driven through the four-bar",
}
_FOUR_BAR_LINKS = (
    Link("wrist_crank", "wrist_crank", Z, 0.06, "four-bar crank"),
    Link("wrist_link", "wrist_link", _unit(0.3, 0.0, 0.06), math.hypot(0.3, 0.06), "four-bar coupler"),
)
_ROLL = {"wrist_roll": "rolls the tool about its axis"}

FAMILY: dict[int, MechanismInfo] = {
    6: MechanismInfo(
        6,
        "palletizing arm: base yaw, shoulder parallelogram, wrist pitch",
        4,
        {**_ARM_JOINTS, "wrist_pitch": "pitches the wrist"},
        _ARM_LINKS + (Link("wrist", "wrist", X, 0.14, "wrist to end effector"),),
    ),
    7: MechanismInfo(
        7,
        "palletizing arm: base yaw, shoulder parallelogram, wrist pitch and roll",
        5,
        {**_ARM_JOINTS, "wrist_pitch": "pitches the wrist", **_ROLL},
        _ARM_LINKS + (Link("wrist", "wrist", X, 0.06, "wrist pitch to roll axis"),),
    ),
    8: MechanismInfo(
        8,
        "palletizing arm: base yaw, shoulder parallelogram, four-bar wrist",
        4,
        {**_ARM_JOINTS, **_FOUR_BAR_JOINTS},
        _ARM_LINKS + _FOUR_BAR_LINKS,
    ),
    9: MechanismInfo(
        9,
        "palletizing arm: base yaw, shoulder parallelogram, four-bar wrist, tool roll",
        5,
        {**_ARM_JOINTS, **_FOUR_BAR_JOINTS, **_ROLL},
        _ARM_LINKS + _FOUR_BAR_LINKS,
    ),
    10: MechanismInfo(
        10,
        "palletizing arm: base yaw, shoulder parallelogram, five-bar wrist, tool roll",
        6,
        {
            **_ARM_JOINTS,
            "fivebar_l": "turns the left five-bar crank (input 1)",
            "distal_l_p": "joint between left crank and left distal link",
            "fivebar_r": "turns the right five-bar crank (input 2)",
            "distal_r_p": "joint between right crank and right distal link",
            **_ROLL,
        },
        _ARM_LINKS
        + (
            Link("fivebar_l", "fivebar_l", Z, 0.1, "left five-bar crank"),
            Link("distal_l", "distal_l", (0.6, 0.0, 0.8), 0.125, "left distal link, carries the tool"),
            Link("fivebar_r", "fivebar_r", Z, 0.1, "right five-bar crank"),
            Link("distal_r", "distal_r", (-0.6, 0.0, 0.8), 0.125, "right distal link"),
        ),
    ),
}
DOFS = tuple(FAMILY)
