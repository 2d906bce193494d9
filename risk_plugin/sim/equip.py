"""Which vehicles carry the plugin (and, for recorded traffic, which drivers are careless).

Every per-vehicle decision is a hash of (seed, vehicle id), never a draw from a shared random
stream: the decision for one vehicle does not depend on which vehicles departed before it, so the
same seed equips the same vehicles in ``run``, ``generate --sumocfg`` and a sweep, whatever the
insertion order or the number of workers.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

from risk_plugin.errors import FieldError


def vehicle_hash64(seed: int, vehicle_id: str, *, salt: str = "") -> int:
    """A 64-bit number fixed by (salt, seed, vehicle id): the one per-vehicle hash of the project."""
    key = f"{salt}:{int(seed)}:{vehicle_id}" if salt else f"{int(seed)}:{vehicle_id}"
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")


def vehicle_unit(seed: int, vehicle_id: str, *, salt: str = "") -> float:
    """A uniform number in [0, 1) fixed by (salt, seed, vehicle id)."""
    return vehicle_hash64(seed, vehicle_id, salt=salt) / 2.0**64


def sensor_seed(seed: int, vehicle_id: str) -> int:
    """The seed of a vehicle's sensor noise: the same in recording and serving."""
    return vehicle_hash64(seed, vehicle_id, salt="sensors")


# SUMO's vehicle classes (sumo.dlr.de/docs/Definition_of_Vehicles,_Vehicle_Types,_and_Routes.html#abstract_vehicle_class)
SUMO_VCLASSES = ("ignoring", "private", "emergency", "authority", "army", "vip", "pedestrian", "passenger", "hov",
                 "taxi", "bus", "coach", "delivery", "truck", "trailer", "motorcycle", "moped", "bicycle",
                 "scooter", "evehicle", "tram", "rail_urban", "rail", "rail_electric", "rail_fast", "ship",
                 "container", "cable_car", "subway", "aircraft", "wheelchair", "drone", "custom1", "custom2")
# the classes the shipped models were trained on (docs/traffic.md: the factory makes passenger cars
# only): a bicycle or a bus would get a car's camera rig and a model that never saw one
TRAINED_VCLASSES = ("passenger",)


def checked_vclasses(vclasses: tuple[str, ...] | None, *, owner: str,
                     field: str = "equip_vclasses") -> tuple[str, ...] | None:
    """``vclasses`` as a tuple (None: every class), or a FieldError of ``owner.field`` naming an unknown
    class: the check of :class:`EquipPolicy`, for the configs that hold its classes."""
    if vclasses is None:
        return None
    try:
        return EquipPolicy(vclasses=tuple(vclasses)).vclasses
    except FieldError as exc:
        raise FieldError(owner, field, exc.problem) from None


@dataclass(frozen=True, kw_only=True)
class EquipPolicy:
    """Which vehicles carry the plugin: listed ids, a vType, or each with ``probability`` (seeded)
    among the vehicles of ``vclasses`` (None: every class; listed ids and the vType are equipped
    whatever their class)."""

    ids: tuple[str, ...] = ()
    vtype: str | None = None
    probability: float = 0.0
    seed: int = 0
    max_equipped: int | None = None  # at most this many equipped vehicles at once
    vclasses: tuple[str, ...] | None = TRAINED_VCLASSES

    def __post_init__(self) -> None:
        if self.vclasses is not None:
            unknown = [c for c in self.vclasses if c not in SUMO_VCLASSES]
            if unknown or not self.vclasses:
                raise FieldError("EquipPolicy", "vclasses",
                                 f"has unknown vClass(es) {', '.join(map(repr, unknown))}: SUMO's are "
                                 f"{', '.join(SUMO_VCLASSES)}" if unknown else "names no vClass (all: every class)")
        if not (0.0 <= self.probability <= 1.0):
            raise FieldError("EquipPolicy", "probability", f"must be in [0, 1], got {self.probability}")
        if self.max_equipped is not None and self.max_equipped < 0:
            raise FieldError("EquipPolicy", "max_equipped", f"must be >= 0, got {self.max_equipped}")

    def equips(self, vehicle_id: str, type_id: str, vclass: str | None = None) -> bool:
        """Whether the vehicle carries the plugin; ``vclass`` None: its class is not known (not filtered)."""
        if vehicle_id in self.ids or (self.vtype is not None and type_id == self.vtype):
            return True
        if self.probability <= 0.0:
            return False
        if vclass is not None and self.vclasses is not None and vclass not in self.vclasses:
            return False
        return vehicle_unit(self.seed, vehicle_id) < self.probability

    @property
    def needs_vclass(self) -> bool:
        """Whether :meth:`equips` can use a vehicle's class (else it is not worth asking SUMO for it)."""
        return self.probability > 0.0 and self.vclasses is not None

    @property
    def empty(self) -> bool:
        return not self.ids and self.vtype is None and self.probability <= 0.0
