"""Where the robot description lives, and the few facts read straight from the URDF."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
SCENARIOS_DIR = Path(__file__).resolve().parent / "scenarios"
TRAY_LINK = "tray"
JOINT_NAMES = tuple(f"joint_{i}" for i in range(1, 7))


@dataclass(frozen=True)
class TrayFootprint:
    """The tray's top surface in E, m: x in [x_min, x_max], y in [y_min, y_max], z = z_top."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    z_top: float


def urdf_path(name: str) -> Path:
    """Resolve a URDF name relative to the assets folder (absolute paths pass through)."""
    path = Path(name)
    return path if path.is_absolute() else ASSETS_DIR / path


def tray_footprint(urdf: Path) -> TrayFootprint:
    """Read the tray's collision box from the URDF: the one place its size is written."""
    root = ET.parse(urdf).getroot()
    link = root.find(f"./link[@name='{TRAY_LINK}']")
    if link is None:
        raise ValueError(f"{urdf} has no link named {TRAY_LINK!r}")
    box = link.find("./collision/geometry/box")
    origin = link.find("./collision/origin")
    sx, sy, sz = (float(v) for v in box.get("size").split())
    ox, oy, oz = (float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split())
    return TrayFootprint(ox - sx / 2, ox + sx / 2, oy - sy / 2, oy + sy / 2, oz + sz / 2)
