"""What every simulator does before it writes: refuse a non-empty output directory, load the
tank config (the bundled example by default) and check it has the section to simulate."""

from __future__ import annotations

from pathlib import Path

from ..config import TankConfig, load_tank_config
from ..errors import HippolocError


def prepare(out_dir: str | Path, tank_path: str | Path | None, section: str) -> tuple[Path, Path, TankConfig]:
    from ..config import example_tank_path

    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise HippolocError("output directory exists and is not empty", out_dir)
    tank_path = Path(tank_path) if tank_path else example_tank_path()
    tank = load_tank_config(tank_path)
    if getattr(tank, section) is None:
        raise HippolocError(f"the tank config has no [{section}] section to simulate", tank_path)
    return out_dir, tank_path, tank
