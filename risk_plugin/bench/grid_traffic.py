"""Big traffic for the soak: a ``netgenerate`` grid with ``randomTrips.py`` demand, made with SUMO's
own tools from a seed (nothing is committed; the same arguments give the same files).

``build_grid_traffic(out_dir, config)`` writes ``grid.net.xml``, ``grid.trips.xml`` and
``grid.sumocfg`` into ``out_dir``. Insertions stop at ``insert_until_s`` so that the number of
vehicles in the network rises to a plateau of more than a thousand and then drains, instead of
growing until the grid locks up (a 10×10 grid with a vehicle every 0.1 s holds about 1,200 after
100 s and keeps growing while insertions go on).
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

from risk_plugin.data.factory import call_tool, sumo_tool
from risk_plugin.errors import FieldError


@dataclass(frozen=True, kw_only=True)
class GridTrafficConfig:
    grid: int = 10  # junctions per side
    edge_m: float = 200.0
    lanes: int = 2
    speed_mps: float = 13.9
    period_s: float = 0.1  # one departure every period_s
    insert_until_s: float = 150.0
    min_trip_m: float = 800.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.grid, int) and 2 <= self.grid <= 50):
            raise FieldError("GridTrafficConfig", "grid", f"must be an integer in [2, 50], got {self.grid}")
        if not (isinstance(self.lanes, int) and 1 <= self.lanes <= 4):
            raise FieldError("GridTrafficConfig", "lanes", f"must be an integer in [1, 4], got {self.lanes}")
        for name in ("edge_m", "speed_mps", "period_s", "insert_until_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise FieldError("GridTrafficConfig", name, f"must be a finite number > 0, got {v}")


def build_grid_traffic(out_dir: str | Path, config: GridTrafficConfig) -> Path:
    """Write the grid net, its random trips and a sumocfg into ``out_dir``; returns the sumocfg."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = config
    call_tool([str(sumo_tool("bin/netgenerate")), "--grid", "--grid.number", str(c.grid),
           "--grid.length", repr(float(c.edge_m)), "--default.lanenumber", str(c.lanes),
           "--default.speed", repr(float(c.speed_mps)), "--tls.guess", "true", "--seed", str(c.seed),
           "-o", "grid.net.xml"], out, "netgenerate")
    call_tool([sys.executable, str(sumo_tool("tools/randomTrips.py")), "-n", "grid.net.xml", "-o", "grid.trips.xml",
           "--period", repr(float(c.period_s)), "--end", repr(float(c.insert_until_s)), "--seed", str(c.seed),
           "--min-distance", repr(float(c.min_trip_m)), "--fringe-factor", "5"], out, "randomTrips.py")
    cfg = out / "grid.sumocfg"
    cfg.write_text('<configuration><input><net-file value="grid.net.xml"/><route-files value="grid.trips.xml"/>'
                   '</input></configuration>\n')
    return cfg
