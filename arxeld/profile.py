"""Printer profiles: the nozzle, filament, machine, motion and firmware facts of one printer.

Profiles are YAML. Built-in ones ship as package data in ``arxeld.profiles`` and are named
by file stem; any other profile is a path.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .errors import ArxelError, load_yaml, validate
from .geometry.nozzle import PLAN_MARGIN_MM


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# No part of a hot end, nor a strand's motion, is a metre long: sizes past this are refused
# where they are read (numbers near the top of the double range overflow the planner's
# geometry into a traceback otherwise).
HOT_END_MM = 1000.0

# Cura's fdmprinter default for machine_head_with_fans_polygon, which its Anycubic Kossel
# definition inherits: 20 mm to one side, 10 mm to the other three, around the nozzle.
CURA_HEAD_POLYGON = ((-20.0, 10.0), (10.0, 10.0), (10.0, -10.0), (-20.0, -10.0))


class Nozzle(_Strict):
    """The hot end of DESIGN.md: a tip of radius r, a cone of half-angle θ up to the nozzle
    length L (tip to the lowest part of the print head), and the head's footprint above it."""

    diameter_mm: float = Field(0.4, gt=0, le=HOT_END_MM)
    tip_outer_diameter_mm: float = Field(1.0, gt=0, le=HOT_END_MM)
    cone_half_angle_deg: float = Field(45.0, gt=0, lt=90)
    cone_length_mm: float = Field(3.0, gt=0, le=HOT_END_MM,
                                  description="nozzle length: tip to the lowest part of the print head")
    head_polygon_mm: tuple[tuple[float, float], ...] = Field(
        CURA_HEAD_POLYGON, description="the print head's footprint around the nozzle: 3 to 64 (x, y) corners, mm, "
                                       "in the printer's frame")
    joint_radius_mm: float = Field(0.5, ge=0, le=HOT_END_MM)
    clearance_mm: float = Field(1.0, ge=0, le=HOT_END_MM)

    @field_validator("head_polygon_mm")
    @classmethod
    def _bounded(cls, v):
        # Counted here, after the corners validated: a bad corner is one error, not two.
        if not 3 <= len(v) <= 64:
            raise ValueError(f"the head polygon has {len(v)} corners; give 3 to 64")
        if any(abs(c) > HOT_END_MM for pt in v for c in pt):
            raise ValueError(f"head polygon coordinates must be within {HOT_END_MM:g} mm of the nozzle")
        return v


class Filament(_Strict):
    diameter_mm: float = Field(1.75, gt=0)
    density_g_cm3: float = Field(1.24, gt=0)
    material: str = "PLA"


class Machine(_Strict):
    kind: Literal["delta"] = "delta"
    build_radius_mm: float = Field(gt=0)
    build_height_mm: float = Field(gt=0)


class StrokeSpeeds(_Strict):
    bottom: float = Field(5.0, gt=0)
    up: float = Field(5.0, gt=0)
    down: float = Field(5.0, gt=0)
    flat: float = Field(5.0, gt=0)
    travel: float = Field(100.0, gt=0)


class StrokeFlows(_Strict):
    bottom: float = Field(100.0, gt=0, le=400)
    up: float = Field(100.0, gt=0, le=400)
    down: float = Field(100.0, gt=0, le=400)
    flat: float = Field(100.0, gt=0, le=400)


class Wire(_Strict):
    """Spatial-printing motion primitives; defaults are Cura Wire Printing's."""

    strategy: Literal["compensate", "knot", "retract"] = "compensate"
    line_width_mm: float = Field(0.4, gt=0, le=HOT_END_MM)
    dwell_up_s: float = Field(0.0, ge=0)
    dwell_down_s: float = Field(0.0, ge=0)
    dwell_flat_s: float = Field(0.1, ge=0)
    ease_up_mm: float = Field(0.3, ge=0, le=HOT_END_MM)
    knot_mm: float = Field(0.6, ge=0, le=HOT_END_MM)
    fall_down_mm: float = Field(0.5, ge=0, le=HOT_END_MM)
    drag_along_mm: float = Field(0.6, ge=0, le=HOT_END_MM)
    straight_before_down_pct: float = Field(20.0, ge=0, le=100)
    retract_mm: float = Field(1.0, ge=0, le=HOT_END_MM)
    retract_min_travel_mm: float = Field(1.5, ge=0, le=HOT_END_MM)
    min_slab_mm: float = Field(1.0, gt=0, le=HOT_END_MM,
                               description="shortest slab a floor is printed in; sets the smallest arxel")


class Motion(_Strict):
    """Accelerations for the time estimate; defaults are stock Marlin's Configuration.h
    (DEFAULT_ACCELERATION, DEFAULT_TRAVEL_ACCELERATION and DEFAULT_RETRACT_ACCELERATION,
    the last for moves of the extruder alone: 3000 mm/s² each)."""

    acceleration_mm_s2: float = Field(3000.0, gt=0)
    travel_acceleration_mm_s2: float = Field(3000.0, gt=0)
    retract_acceleration_mm_s2: float = Field(3000.0, gt=0)


class Temperatures(_Strict):
    hotend_c: float = Field(ge=0, le=320)
    bed_c: float = Field(0, ge=0, le=150)


class Preset(_Strict):
    """A preheat preset (``arxelctl preheat NAME``), as Marlin's PREHEAT_n_TEMP_HOTEND/_BED."""

    hotend_c: float = Field(ge=0, le=320)
    bed_c: float = Field(0, ge=0, le=150)


# Marlin's Configuration.h: PREHEAT_2_LABEL "ABS", PREHEAT_2_TEMP_HOTEND 240, PREHEAT_2_TEMP_BED 110.
# PREHEAT_1 (PLA) is the profile's own temperatures.
MARLIN_ABS = Preset(hotend_c=240, bed_c=110)


class GcodeTemplates(_Strict):
    start: str = ""
    end: str = ""
    # Sent when a print is paused and before it resumes (as OctoPrint's pause scripts):
    # e.g. pause "G60 S0 / G91 / G1 Z10 / G90 / G1 X0 Y-120" parks, resume "G61 XYZ S0" returns.
    pause: str = ""
    resume: str = ""


class Firmware(_Strict):
    """What the host must know of the firmware to stream to it safely."""

    flavor: Literal["marlin"] = "marlin"
    baud: int = Field(250000, gt=0)
    rx_buffer_bytes: int = Field(128, ge=32)
    bufsize: int = Field(4, ge=1)
    max_cmd_size: int = Field(96, ge=32)
    advanced_ok: bool = False
    emergency_parser: bool = False


class Profile(_Strict):
    name: str
    description: str = ""
    resolution_mm: float = Field(gt=0, description="default arxel edge R when a job gives none")
    nozzle: Nozzle = Nozzle()
    filament: Filament = Filament()
    machine: Machine
    speeds_mm_s: StrokeSpeeds = StrokeSpeeds()
    flow_pct: StrokeFlows = StrokeFlows()
    wire: Wire = Wire()
    motion: Motion = Motion()
    temperatures: Temperatures
    gcode: GcodeTemplates = GcodeTemplates()
    firmware: Firmware = Firmware()
    presets: dict[str, Preset] | None = Field(None, description="preheat presets by name (default: PLA at the "
                                              "profile's temperatures, ABS at Marlin's 240/110 °C)")

    @property
    def heat_presets(self) -> dict[str, Preset]:
        """The profile's presets, or Marlin's two defaults with PLA at this profile's temperatures."""
        if self.presets:
            return dict(self.presets)
        return {"PLA": Preset(hotend_c=self.temperatures.hotend_c, bed_c=self.temperatures.bed_c), "ABS": MARLIN_ABS}

    @model_validator(mode="after")
    def _slab_fits(self):
        if self.tallest_beside_tip_mm <= 0:
            raise ValueError(f"nozzle.cone_length_mm ({self.nozzle.cone_length_mm:g}) leaves no room for a slab: it "
                             f"must exceed half the line width plus {PLAN_MARGIN_MM:g} mm")
        return self

    @model_validator(mode="after")
    def _travel_clears(self):
        # A travel that cannot go straight goes over everything printed, clearance_mm above the
        # highest point; the strand there is as wide as the line, so any lower the tip sweeps
        # through its top (the audit's rule: a strand within half a line width below the tip).
        half = self.wire.line_width_mm / 2
        if self.nozzle.clearance_mm < half:
            raise ValueError(f"nozzle.clearance_mm ({self.nozzle.clearance_mm:g}) is less than half the line width "
                             f"({half:g} mm): a travel over printed material would sweep through its top strand; "
                             f"give at least {half:g}")
        return self

    @property
    def tallest_beside_tip_mm(self) -> float:
        """The tallest printed material that may stand beside the tip anywhere under the head:
        the nozzle length less half a strand and the planner's margin. Anything taller is
        struck by the head, so floors are printed in slabs no taller than this."""
        return self.nozzle.cone_length_mm - self.wire.line_width_mm / 2 - PLAN_MARGIN_MM

    @property
    def min_slab_height_mm(self) -> float:
        return min(self.wire.min_slab_mm, self.tallest_beside_tip_mm)

    @property
    def min_arxel_edge_mm(self) -> float:
        """Smallest arxel edge s at which neighbours' posts clear each other, printed in the
        shortest slab h: the tip beside a post h tall needs s > r + w/2 + h·tan θ (r with the
        planner's margin, w the strand). Rounded up to 0.01 mm, and never below the tip plus
        the travel clearance."""
        n = self.nozzle
        r = n.tip_outer_diameter_mm / 2 + PLAN_MARGIN_MM
        t = math.tan(math.radians(n.cone_half_angle_deg))
        edge = r + self.wire.line_width_mm / 2 + self.min_slab_height_mm * t
        return max(math.ceil(round(edge * 100, 6)) / 100, n.tip_outer_diameter_mm + n.clearance_mm)


def builtin_names() -> list[str]:
    """Names of the profiles shipped with arxeld."""
    return sorted(p.name[:-5] for p in resources.files("arxeld.profiles").iterdir() if p.name.endswith(".yaml"))


def builtin_path(name: str) -> Path:
    return Path(str(resources.files("arxeld.profiles") / f"{name}.yaml"))


def load_profile(ref: str | Path, base_dir: Path | None = None, key: str = "profile", referrer: Path | None = None) -> Profile:
    """Load a profile by built-in name or path (relative to ``base_dir``)."""
    ref = str(ref)
    if ref in builtin_names():
        path = builtin_path(ref)
    else:
        path = Path(ref)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        if not path.is_file():
            raise ArxelError(referrer, key, f"no built-in profile or file named '{ref}'",
                             "use one of " + ", ".join(builtin_names()) + " or a path to a profile YAML")
    return validate(Profile, load_yaml(path), path)
