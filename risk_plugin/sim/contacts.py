"""What a contact is, and which contacts count as collisions (the truth rule).

Two accounts see contacts: SUMO's collision list (its car-following and junction models) and the
oriented-box check of the frame loop (every step, the footprints of a tracked vehicle and its
nearest neighbour). SUMO's junction model misses some real crossings; the boxes also see
artefacts of SUMO's geometry: a cyclist on a bicycle lane that joins the next lane inside its
neighbour's footprint, two cars touching while both creep in a queue. Every contact is therefore
described when it happens (:class:`ContactEvent`: who, vehicle classes, speeds, relative speed,
angle, overlap depth, lanes, who saw it) and given a *kind* by its geometry
(:func:`contact_kind`); :class:`TruthRule` then says which kinds count as collisions.

Kinds (checked in this order):

* ``touch``: the relative speed is below walking speed (1.4 m/s, 5 km/h): no harm is done at that
  speed whatever the geometry; a standstill touch in a queue.
* ``cyclists_merging``: two bicycles heading the same way (within 30°): SUMO lets cyclists share
  and join lanes side by side; their boxes overlap where a bicycle lane meets the next lane.
* ``head_on``: headings more than 150° apart.
* ``crossing``: headings 30°–150° apart (an angle or side impact at a junction).
* same direction (within 30°): ``rear_end`` when the other vehicle is in line (its centre less than
  half the wider vehicle's width to the side), else ``merging`` when either is inside a junction
  (SUMO's internal lanes, ``:``) or on another edge, else ``side_swipe`` (lanes of one edge).

The rule (the default :class:`TruthRule`) counts every kind but ``touch`` and ``cyclists_merging``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from render.poses import VehicleState
from risk_plugin.errors import FieldError
from risk_plugin.sim.geometry import overlap_depth, state_box

WALKING_SPEED_MPS = 1.4  # 5 km/h
SAME_DIRECTION_DEG = 30.0
HEAD_ON_DEG = 150.0
KINDS = ("touch", "cyclists_merging", "head_on", "crossing", "rear_end", "merging", "side_swipe")
NOT_COLLISIONS = ("touch", "cyclists_merging")  # the default rule's artefacts
SOURCES = ("boxes", "sumo")
TRUTHS = ("rule", "sumo", "any")  # which contacts a score counts as collisions (docs/architecture.md §3)


def heading_difference_deg(a_deg: float, b_deg: float) -> float:
    """The angle between two headings, 0–180°."""
    d = abs(a_deg - b_deg) % 360.0
    return 360.0 - d if d > 180.0 else d


def relative_speed_mps(a: VehicleState, b: VehicleState) -> float:
    """|v_a − v_b| of the two velocity vectors (speed along the heading)."""
    ax, ay = a.speed_mps * math.cos(a.yaw_rad), a.speed_mps * math.sin(a.yaw_rad)
    bx, by = b.speed_mps * math.cos(b.yaw_rad), b.speed_mps * math.sin(b.yaw_rad)
    return math.hypot(ax - bx, ay - by)


def lateral_offset_m(a: VehicleState, b: VehicleState) -> float:
    """How far b's centre is to the side of a's heading line (m, unsigned)."""
    (ax, ay), (bx, by) = a.centre_xy, b.centre_xy
    return abs(-(bx - ax) * math.sin(a.yaw_rad) + (by - ay) * math.cos(a.yaw_rad))


def _edge(lane: str) -> str:
    return lane.rsplit("_", 1)[0] if "_" in lane else lane


def contact_kind(a: VehicleState, b: VehicleState, *, vclass: str = "passenger", other_vclass: str = "passenger",
                 lane: str = "", other_lane: str = "") -> str:
    """The kind of a contact between ``a`` and ``b`` (module docstring)."""
    if relative_speed_mps(a, b) < WALKING_SPEED_MPS:
        return "touch"
    angle = heading_difference_deg(a.angle_deg, b.angle_deg)
    if vclass == other_vclass == "bicycle" and angle <= SAME_DIRECTION_DEG:
        return "cyclists_merging"
    if angle > HEAD_ON_DEG:
        return "head_on"
    if angle > SAME_DIRECTION_DEG:
        return "crossing"
    if lateral_offset_m(a, b) < 0.5 * max(a.width_m, b.width_m):
        return "rear_end"
    internal = lane.startswith(":") or other_lane.startswith(":")
    if internal or (lane and other_lane and _edge(lane) != _edge(other_lane)):
        return "merging"
    return "side_swipe"


@dataclass(frozen=True)
class ContactEvent:
    """One contact of a tracked vehicle with another, when one account first saw it."""

    vehicle_id: str
    other_id: str
    time_s: float
    source: str  # "boxes" (footprints overlap) or "sumo" (SUMO's collision list)
    kind: str
    vclass: str
    other_vclass: str
    speed_mps: float
    other_speed_mps: float
    relative_speed_mps: float
    angle_deg: float  # between the headings
    overlap_depth_m: float
    lane: str
    other_lane: str
    sumo_type: str = ""  # SUMO's collision type for source "sumo"

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def describe_contact(a: VehicleState, b: VehicleState, *, time_s: float, source: str, vclass: str,
                     other_vclass: str, lane: str, other_lane: str, sumo_type: str = "") -> ContactEvent:
    """A :class:`ContactEvent` of ``a`` touching ``b`` from their states at that step."""
    if source not in SOURCES:
        raise ValueError(f"contact source must be one of {', '.join(SOURCES)}, got {source!r}")
    return ContactEvent(
        vehicle_id=a.vehicle_id, other_id=b.vehicle_id, time_s=float(time_s), source=source,
        kind=contact_kind(a, b, vclass=vclass, other_vclass=other_vclass, lane=lane, other_lane=other_lane),
        vclass=vclass, other_vclass=other_vclass, speed_mps=float(a.speed_mps), other_speed_mps=float(b.speed_mps),
        relative_speed_mps=relative_speed_mps(a, b), angle_deg=heading_difference_deg(a.angle_deg, b.angle_deg),
        overlap_depth_m=overlap_depth(state_box(a), state_box(b)), lane=lane, other_lane=other_lane,
        sumo_type=sumo_type)


@dataclass(frozen=True, kw_only=True)
class TruthRule:
    """Which contacts count as collisions: every kind but ``excluded_kinds``."""

    excluded_kinds: tuple[str, ...] = NOT_COLLISIONS

    def __post_init__(self) -> None:
        object.__setattr__(self, "excluded_kinds", tuple(self.excluded_kinds))
        unknown = [k for k in self.excluded_kinds if k not in KINDS]
        if unknown:
            raise FieldError("TruthRule", "excluded_kinds", f"unknown contact kind {unknown[0]!r} "
                             f"(kinds: {', '.join(KINDS)})")

    def counts(self, event: ContactEvent | dict) -> bool:
        kind = event["kind"] if isinstance(event, dict) else event.kind
        return kind not in self.excluded_kinds


def collision_times(events: list[ContactEvent | dict], *, rule: TruthRule | None = None) -> dict[str, dict[str, float]]:
    """Each vehicle's first collision by each truth (:data:`TRUTHS`): ``rule`` the first contact the
    rule counts (by either account), ``sumo`` the first SUMO reported, ``any`` the first contact of all."""
    rule = rule or TruthRule()
    out: dict[str, dict[str, float]] = {t: {} for t in TRUTHS}
    for e in events:
        d = e if isinstance(e, dict) else e.as_dict()
        vid, t = str(d["vehicle_id"]), float(d["time_s"])
        hits = ["any"] + (["sumo"] if d["source"] == "sumo" else []) + (["rule"] if rule.counts(d) else [])
        for truth in hits:
            if vid not in out[truth] or t < out[truth][vid]:
                out[truth][vid] = t
    return out


def check_truth(truth: str) -> str:
    """``truth`` if it is a known truth, else a one-line error naming the known ones."""
    if truth not in TRUTHS:
        from risk_plugin.errors import UserError

        raise UserError(f"unknown --truth {truth!r}: one of {', '.join(TRUTHS)}")
    return truth


def first_contacts(events: list[ContactEvent | dict], *, match_s: float = 1.0,
                   rule: TruthRule | None = None) -> list[dict[str, object]]:
    """Each vehicle's first contact (the earliest event by either account), with whether SUMO
    reported a collision of that vehicle within ``match_s`` of it and whether the rule counts it."""
    rule = rule or TruthRule()
    by_vehicle: dict[str, list[dict]] = {}
    for e in events:
        d = e if isinstance(e, dict) else e.as_dict()
        by_vehicle.setdefault(str(d["vehicle_id"]), []).append(d)
    out = []
    for _, evs in sorted(by_vehicle.items()):
        first = min(evs, key=lambda d: (float(d["time_s"]), d["source"] != "boxes"))
        sumo = [float(d["time_s"]) for d in evs if d["source"] == "sumo"]
        out.append({**first, "sumo_reported": bool(sumo) and min(sumo) - float(first["time_s"]) <= match_s + 1e-9,
                    "counts": rule.counts(first)})
    return out


def contact_kinds_table(contacts: list[dict[str, object]]) -> list[dict[str, object]]:
    """Per kind (:data:`KINDS` order): how many first contacts, how many SUMO reported, how many the
    rule counts, their median relative speed and overlap depth, and the vehicle-class pairs seen."""
    import statistics

    rows = []
    for kind in KINDS:
        of = [c for c in contacts if c["kind"] == kind]
        if not of:
            continue
        pairs: dict[str, int] = {}
        for c in of:
            key = "–".join(sorted((str(c["vclass"]), str(c["other_vclass"]))))
            pairs[key] = pairs.get(key, 0) + 1
        rows.append({"kind": kind, "contacts": len(of), "sumo_reported": sum(bool(c["sumo_reported"]) for c in of),
                     "counted": sum(bool(c["counts"]) for c in of),
                     "median_relative_speed_mps": statistics.median(float(c["relative_speed_mps"]) for c in of),
                     "median_overlap_depth_m": statistics.median(float(c["overlap_depth_m"]) for c in of),
                     "class_pairs": dict(sorted(pairs.items(), key=lambda kv: -kv[1]))})
    return rows


def contact_kinds_markdown(rows: list[dict[str, object]]) -> str:
    lines = ["| kind | contacts | SUMO reported | counted by the rule | median relative speed m/s | "
             "median overlap m | vehicle classes |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        classes = ", ".join(f"{k} {v}" for k, v in r["class_pairs"].items())  # type: ignore[union-attr]
        lines.append(f"| {r['kind']} | {r['contacts']} | {r['sumo_reported']} | {r['counted']} | "
                     f"{r['median_relative_speed_mps']:.2f} | {r['median_overlap_depth_m']:.2f} | {classes} |")
    return "\n".join(lines) + "\n"
