"""Parametric two-jaw grippers: the `GripperSpec` and the catalogue G0-G6.

Geometry (all lengths in metres, along the flange z axis unless stated):

    flange --adapter--> palm top --palm_height--> palm bottom --finger_length--> fingertip

The finger pads (``pad_width`` x ``finger_thickness`` x ``pad_height``) sit at the tip of each
finger; the tool centre point (TCP) is midway between the pads, at the pads' mid-height.
Hence ``tcp_offset = adapter + palm_height + finger_length - pad_height / 2`` and the palm
height is derived from the other fields (it must come out >= ``MIN_PALM_HEIGHT``).

The catalogue mirrors the grippers of the paper's figure; the exact dimensions are this
project's (one table, below). ``max_opening`` is the distance between the inner pad faces
at full travel, so it may not exceed ``2 * finger_travel``.
"""

from __future__ import annotations

import dataclasses

from envs.checks import check_range

MIN_PALM_HEIGHT = 0.02  # m: the palm must house the finger guides.


@dataclasses.dataclass(frozen=True)
class GripperSpec:
    """A parallel two-jaw gripper, validated at construction.

    Attributes:
      name: identifier used in tables (catalogue id or a name built from grid values).
      tcp_offset: flange -> TCP distance along the flange z axis (m).
      max_opening: inner pad distance at full finger travel (m).
      finger_travel: stroke of each finger (m); ``max_opening <= 2 * finger_travel``.
      finger_length: finger length below the palm, pad included (m).
      finger_thickness: finger/pad thickness along the closing axis (m).
      pad_width: pad extent across the closing axis (m).
      pad_height: pad extent along the finger (m); the pad sits at the fingertip.
      friction: sliding friction coefficient of the pads.
      mass: total mass of adapter, palm and fingers (kg).
      adapter: flange -> palm spacer length (m).
      grip_force: squeeze force limit of the finger actuator (N).
    """

    name: str
    tcp_offset: float
    max_opening: float
    finger_travel: float
    finger_length: float
    finger_thickness: float = 0.012
    pad_width: float = 0.02
    pad_height: float = 0.018
    friction: float = 1.0
    mass: float = 0.73
    adapter: float = 0.0
    grip_force: float = 40.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name={self.name!r} must be a non-empty string")
        check_range("tcp_offset", self.tcp_offset, 0.0, 0.40, low_open=True)
        check_range("max_opening", self.max_opening, 0.0, 0.25, low_open=True)
        check_range("finger_travel", self.finger_travel, 0.0, 0.125, low_open=True)
        check_range("finger_length", self.finger_length, 0.0, 0.30, low_open=True)
        check_range("finger_thickness", self.finger_thickness, 0.0, 0.05, low_open=True)
        check_range("pad_width", self.pad_width, 0.0, 0.08, low_open=True)
        check_range("pad_height", self.pad_height, 0.0, self.finger_length, low_open=True)
        check_range("friction", self.friction, 0.0, 3.0, low_open=True)
        check_range("mass", self.mass, 0.0, 10.0, low_open=True)
        check_range("adapter", self.adapter, 0.0, 0.20)
        check_range("grip_force", self.grip_force, 0.0, 500.0, low_open=True)
        if self.max_opening > 2 * self.finger_travel + 1e-12:
            raise ValueError(
                f"max_opening={self.max_opening!r} exceeds the finger travel: allowed "
                f"(0, {2 * self.finger_travel:.4g}] (= 2 * finger_travel)"
            )
        palm = self.palm_height
        if palm < MIN_PALM_HEIGHT - 1e-12:
            low = self.adapter + MIN_PALM_HEIGHT + self.finger_length - self.pad_height / 2
            raise ValueError(
                f"tcp_offset={self.tcp_offset!r} leaves a palm of {palm:.4f} m: allowed "
                f"[{low:.4f}, 0.4] for finger_length={self.finger_length}, "
                f"adapter={self.adapter}, pad_height={self.pad_height}"
            )

    @property
    def palm_height(self) -> float:
        """Palm extent along the flange z axis (m), derived from the other lengths."""
        return self.tcp_offset - self.adapter - self.finger_length + self.pad_height / 2

    @property
    def fingertip_offset(self) -> float:
        """Flange -> fingertip distance along the flange z axis (m)."""
        return self.tcp_offset + self.pad_height / 2

    @property
    def finger_mass(self) -> float:
        """Mass of one finger (kg): a tenth of the gripper, at least 15 g."""
        return max(0.1 * self.mass, 0.015)

    def replace(self, **changes) -> GripperSpec:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)


# The catalogue (one table). G0 is the Franka hand with flexible tips (the training
# configuration); G1-G4 are 3D-printed fingers on the same hand; G5 a Robotiq 2F-85 on its
# coupling; G6 a Robotiq 3F modelled as two jaws (too heavy for the Franka).
GRIPPERS: dict[str, GripperSpec] = {
    g.name: g
    for g in (
        GripperSpec("G0", 0.1034, 0.080, 0.040, 0.054, mass=0.73),
        GripperSpec("G1", 0.2134, 0.080, 0.040, 0.164, mass=0.80),
        GripperSpec("G2", 0.1434, 0.080, 0.040, 0.094, mass=0.76),
        GripperSpec("G3", 0.1234, 0.100, 0.050, 0.074, mass=0.78),
        GripperSpec("G4", 0.0734, 0.080, 0.040, 0.024, mass=0.71),
        GripperSpec(
            "G5",
            0.1500,
            0.085,
            0.0425,
            0.050,
            finger_thickness=0.014,
            pad_width=0.022,
            pad_height=0.025,
            mass=0.925,
            adapter=0.011,
        ),
        GripperSpec(
            "G6",
            0.2300,
            0.155,
            0.0775,
            0.090,
            finger_thickness=0.018,
            pad_width=0.03,
            pad_height=0.03,
            mass=2.3,
            adapter=0.02,
            grip_force=60.0,
        ),
    )
}

BASE_GRIPPER = "G0"


def get_gripper(gripper: str | GripperSpec) -> GripperSpec:
    """Looks up a catalogue id, or passes a `GripperSpec` through."""
    if isinstance(gripper, GripperSpec):
        return gripper
    if gripper not in GRIPPERS:
        raise ValueError(f"gripper={gripper!r} is unknown: known ids are {sorted(GRIPPERS)}")
    return GRIPPERS[gripper]


MIN_GRID_FINGER = 0.024  # m: G4's fingers, the shortest of the catalogue
GRID_FIELDS = {  # sweepable fields and their short codes in grid gripper names
    "tcp_offset": "d",
    "max_opening": "w",
    "mass": "m",
    "friction": "mu",
    "grip_force": "f",
}


NAME_DECIMALS = 3  # grid gripper names: d0.150_w0.100, the names of every 1-mm grid so far


def grid_decimals(values) -> int:
    """The fewest decimals, at least `NAME_DECIMALS`, at which the distinct ``values`` of one
    grid field are written distinct (0.10:0.11:20 needs 4: 0.1000, 0.1005, ...)."""
    distinct = {float(v) for v in values}
    for decimals in range(NAME_DECIMALS, 18):
        if len({f"{v:.{decimals}f}" for v in distinct}) == len(distinct):
            return decimals
    raise ValueError(f"grid values {sorted(distinct)} cannot be told apart in a name")


def grid_gripper(
    base: str | GripperSpec = BASE_GRIPPER, decimals: dict[str, int] | None = None, **values: float
) -> GripperSpec:
    """A gripper of a sweep grid: ``base`` with some of `GRID_FIELDS` changed.

    The coupled lengths follow the catalogue's own variation (G1-G4 are new fingers on G0's
    hand): a new ``tcp_offset`` keeps the base palm and changes the finger length, down to
    `MIN_GRID_FINGER`; below that the palm shortens instead (down to `MIN_PALM_HEIGHT`). A
    new ``max_opening`` widens the finger travel to at least half the opening. The name is
    built from the values, e.g. ``d0.150_w0.100``, each written with ``decimals[field]``
    decimals (default `NAME_DECIMALS`; a sweep gives each field its `grid_decimals`, so that
    the points of a fine grid get names of their own). Out-of-range values raise ValueError.
    """
    base = get_gripper(base)
    unknown = sorted(set(values) - set(GRID_FIELDS))
    if unknown:
        raise ValueError(f"grid field {unknown[0]!r} is unknown: known {list(GRID_FIELDS)}")
    changes = {k: float(v) for k, v in values.items()}
    if "tcp_offset" in changes:
        palm = base.tcp_offset - base.adapter - base.finger_length + base.pad_height / 2
        length = changes["tcp_offset"] - base.adapter - palm + base.pad_height / 2
        changes["finger_length"] = round(max(length, MIN_GRID_FINGER), 6)
    if "max_opening" in changes:
        changes["finger_travel"] = max(base.finger_travel, changes["max_opening"] / 2)
    decimals = decimals or {}
    name = "_".join(
        f"{GRID_FIELDS[k]}{float(values[k]):.{decimals.get(k, NAME_DECIMALS)}f}"
        for k in GRID_FIELDS
        if k in values
    )
    return base.replace(name=name or base.name, **changes)
