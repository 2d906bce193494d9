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


@dataclass(frozen=True, kw_only=True)
class EquipPolicy:
    """Which vehicles carry the plugin: listed ids, a vType, or each with ``probability`` (seeded)."""

    ids: tuple[str, ...] = ()
    vtype: str | None = None
    probability: float = 0.0
    seed: int = 0
    max_equipped: int | None = None  # at most this many equipped vehicles at once

    def __post_init__(self) -> None:
        if not (0.0 <= self.probability <= 1.0):
            raise FieldError("EquipPolicy", "probability", f"must be in [0, 1], got {self.probability}")
        if self.max_equipped is not None and self.max_equipped < 0:
            raise FieldError("EquipPolicy", "max_equipped", f"must be >= 0, got {self.max_equipped}")

    def equips(self, vehicle_id: str, type_id: str) -> bool:
        if vehicle_id in self.ids or (self.vtype is not None and type_id == self.vtype):
            return True
        if self.probability <= 0.0:
            return False
        return vehicle_unit(self.seed, vehicle_id) < self.probability

    @property
    def empty(self) -> bool:
        return not self.ids and self.vtype is None and self.probability <= 0.0
