"""What the map and the junction tell an equipped vehicle about the junction ahead on its route.

Cameras at 32×32 and a radar see *that* a car closes in, not *who must give way*: a car crossing
ahead of a vehicle that must yield is an ordinary near miss; the same car crossing ahead of one with
right of way, when the other ignores it, is the corpus's collision. An ADAS vehicle knows the
difference from its map (lane, junction, right of way) and the signal's phase (camera or V2X). This
sensor reads exactly that from SUMO for the next junction on the vehicle's route, in
:data:`ROAD_COLUMNS`:

- ``junction_dist_m``: distance left on the current lane to the junction (0 inside a junction;
  ``range_m`` when the route has no junction ahead; at most ``range_m``);
- ``in_junction``: 1 while on a junction's internal lane; the link columns then still describe the
  link being crossed (as last seen on the approach: SUMO's next links from inside a junction are
  already the following junction's);
- ``link_major``, ``link_yield``, ``link_stop``, ``link_red``: the next link's right of way, one of
  four (all 0 when no link is ahead): priority or green (SUMO link states ``G M O``), must yield
  (``g m o Z``), must stop or equal rank (``s w =``: stop sign, all-way stop, right before left),
  red or yellow (``r R u y Y``);
- ``link_foe``: foes are approaching the link now (SUMO's ``hasFoe``, live);
- ``link_open``: SUMO's junction model would let a vehicle enter it now, given the foes approaching
  (``isOpen`` for a default vehicle, live; what a V2X intersection manager would answer);
- ``signal_dist_m``: distance to the next traffic light on the route (``range_m`` when none is
  within it): whether the junction ahead is signalised, which the link state alone does not say
  (a green light and a priority road are both ``link_major``).

Map facts are exact (no noise): the dataset's ``state`` and ``state_true`` agree on these columns.

Reading must not change the traffic. ``vehicle.getNextLinks`` does: it asks each link whether it is
open *for that vehicle*, which draws from the vehicle's random stream for ``jmIgnoreFoeProb`` (the
careless drivers'), so the same seed then gives other trajectories and other collisions (measured:
recorded with it, only 375 of the pre-pass's 434 collisions of 48 nets happened again). So the link is found from the
route (the lane's links to the route's next edge, ``lane.getLinks``, asked for no vehicle), and
``tests/sim/test_road.py`` checks that a run read by this sensor is the run unread, bit for bit.
"""
from __future__ import annotations

from typing import Any

import numpy as np

ROAD_COLUMNS: tuple[str, ...] = ("junction_dist_m", "in_junction", "link_major", "link_yield", "link_stop",
                                 "link_red", "link_foe", "link_open", "signal_dist_m")
ROAD_RANGE_M = 100.0

# SUMO's link states (LinkState): which of the four right-of-way columns each sets
_RIGHT_OF_WAY = {**dict.fromkeys("GMO", 2), **dict.fromkeys("gmoZ", 3), **dict.fromkeys("sw=", 4),
                 **dict.fromkeys("rRuyY", 5)}


def link_columns(link: tuple | None) -> np.ndarray:
    """The six link columns (``link_major`` .. ``link_open``) of one SUMO link tuple
    ``(lane, hasPrio, isOpen, hasFoe, via, state, direction, length)``; zeros for None."""
    out = np.zeros(6, dtype=np.float64)
    if link is not None:
        _, _, is_open, has_foe, _, state, _, _ = link
        k = _RIGHT_OF_WAY.get(str(state)[:1])
        if k is not None:
            out[k - 2] = 1.0
        out[4], out[5] = float(bool(has_foe)), float(bool(is_open))
    return out


class Road:
    """The road sensor of one equipped vehicle: it remembers the link it approached, to describe
    it while the vehicle crosses the junction."""

    def __init__(self, *, range_m: float = ROAD_RANGE_M) -> None:
        self.range_m = float(range_m)
        self._crossing = link_columns(None)  # the link columns of the junction being crossed

    def read(self, sim: Any, vehicle_id: str) -> np.ndarray:
        """One frame's :data:`ROAD_COLUMNS` for ``vehicle_id`` of a running simulation (libsumo or traci)."""
        v = sim.vehicle
        row = np.zeros(len(ROAD_COLUMNS), dtype=np.float64)
        signals = v.getNextTLS(vehicle_id)  # ((tlsID, linkIndex, distance, state), ...), nearest first
        row[8] = min(max(float(signals[0][2]), 0.0), self.range_m) if signals else self.range_m
        lane = str(v.getLaneID(vehicle_id))
        if lane.startswith(":"):  # SUMO's internal lanes are the junctions' own
            row[1] = 1.0
            row[2:8] = self._crossing
            return row
        route, at = v.getRoute(vehicle_id), int(v.getRouteIndex(vehicle_id))
        if 0 <= at < len(route) - 1:
            row[0] = min(max(float(sim.lane.getLength(lane)) - float(v.getLanePosition(vehicle_id)), 0.0), self.range_m)
            row[2:8] = self._crossing = link_columns(_link_to(sim, lane, str(route[at + 1])))
        else:  # the route ends on this edge: no junction ahead
            row[0] = self.range_m
            self._crossing = link_columns(None)
        return row


def _link_to(sim: Any, lane: str, next_edge: str) -> tuple | None:
    """The link from ``lane`` into ``next_edge`` (SUMO's ``(lane, hasPrio, isOpen, hasFoe, via, state,
    direction, length)``); from another lane of the same edge when this one does not lead there (the
    vehicle will change lanes first); None when none does."""
    def into(from_lane: str) -> tuple | None:
        for link in sim.lane.getLinks(from_lane):
            if str(link[0]).rsplit("_", 1)[0] == next_edge:  # lane ids are <edge>_<index>
                return tuple(link)
        return None

    found = into(lane)
    if found is None:
        edge = lane.rsplit("_", 1)[0]
        for i in range(int(sim.edge.getLaneNumber(edge))):
            if f"{edge}_{i}" != lane and (found := into(f"{edge}_{i}")) is not None:
                break
    return found
