"""Reusable car bodies, so mirroring SUMO traffic never creates or removes pybullet bodies per step.

pybullet leaks memory when bodies are created and removed repeatedly, and visual shapes cannot be
rescaled after creation. The pool therefore keeps one cached visual shape per *size class*
(vehicle dimensions rounded to ``resolution_m``) and a free list of bodies per class. A vehicle
that leaves is parked far below the ground and made transparent (alpha 0: TinyRenderer skips such a
shape outright, while an opaque body out of the frustum still costs nearly as much as one in view)
and its body is handed to the next vehicle of the same size. :meth:`BodyPool.show` is that switch;
the bridge also uses it to cull bodies a camera cannot see. Bodies are only ever created, never removed, and their
number is capped by ``max_bodies``: the pool grows to the peak concurrent demand and stays there
(an equipped vehicle gets a body even at the cap, so the cap can be passed by at most their number).

Car shape (vehicle frame: x forward, y left, z up, origin at the footprint centre on the road):
a chassis box over the full length and width from z=0 to 0.6·height, and a cabin box
0.5·length long, 0.9·width wide, from 0.6·height to the full height, centred 0.1·length behind
the centre (its front edge, the A-pillar, at 0.15·length ahead of the centre). The cabin is a
darker shade of the vehicle colour so a car reads as a car, not as a coloured block.
"""
from __future__ import annotations

from dataclasses import dataclass

from render.errors import RenderError

PARK_POSITION = (0.0, 0.0, -1000.0)
CABIN_SHADE = 0.7

SizeKey = tuple[int, int, int]


@dataclass(frozen=True, kw_only=True)
class PoolConfig:
    """How many bodies at most, and how finely vehicle sizes are told apart."""

    max_bodies: int = 256
    resolution_m: float = 0.1

    def __post_init__(self) -> None:
        if self.max_bodies < 1:
            raise RenderError(f"PoolConfig.max_bodies must be >= 1, got {self.max_bodies}")
        if self.resolution_m <= 0:
            raise RenderError(f"PoolConfig.resolution_m must be > 0, got {self.resolution_m}")


def car_parts(length_m: float, width_m: float, height_m: float) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(half extents, centre) of the chassis and cabin boxes, in the vehicle frame (see module doc)."""
    chassis_h = 0.6 * height_m
    cabin_h = height_m - chassis_h
    return [
        ((0.5 * length_m, 0.5 * width_m, 0.5 * chassis_h), (0.0, 0.0, 0.5 * chassis_h)),
        ((0.25 * length_m, 0.45 * width_m, 0.5 * cabin_h), (-0.1 * length_m, 0.0, chassis_h + 0.5 * cabin_h)),
    ]


class BodyPool:
    """Car bodies keyed by vehicle id, reused across steps; see the module docstring for why."""

    def __init__(self, client: int, config: PoolConfig | None = None) -> None:
        from render._pybullet import load

        pybullet = load()

        self._p = pybullet
        self._client = client
        self.config = config or PoolConfig()
        self._shapes: dict[SizeKey, int] = {}
        self._free: dict[SizeKey, list[int]] = {}
        self._assigned: dict[str, tuple[SizeKey, int]] = {}
        self._colour: dict[int, tuple[float, float, float, float]] = {}  # the vehicle's colour
        self._applied: dict[int, tuple[float, float, float, float]] = {}  # what pybullet has now
        self._shown: dict[int, bool] = {}
        self._n_bodies = 0

    # ------------------------------------------------------------------ bookkeeping
    @property
    def n_bodies(self) -> int:
        """Bodies this pool has created (in use + parked); never decreases; above max_bodies only for equipped vehicles."""
        return self._n_bodies

    @property
    def active_ids(self) -> set[str]:
        return set(self._assigned)

    def body_of(self, vehicle_id: str) -> int | None:
        entry = self._assigned.get(vehicle_id)
        return entry[1] if entry else None

    def size_key(self, length_m: float, width_m: float, height_m: float) -> SizeKey:
        r = self.config.resolution_m
        key = (round(length_m / r), round(width_m / r), round(height_m / r))
        if min(key) < 1:
            raise RenderError(f"vehicle dimensions must be positive, got {length_m} x {width_m} x {height_m} m")
        return key

    # ------------------------------------------------------------------ verbs
    def acquire(self, vehicle_id: str, length_m: float, width_m: float, height_m: float, *,
                beyond_cap: bool = False) -> int | None:
        """Body for ``vehicle_id`` with these dimensions; ``None`` when the pool is exhausted.

        A vehicle whose size class changed gets a body of the new class (the old one is parked).
        ``beyond_cap``: create a body even at ``max_bodies`` (the bridge asks it for equipped
        vehicles only, whose cameras must see themselves drawn; bodies of other size classes parked
        at the cap could never serve them).
        """
        key = self.size_key(length_m, width_m, height_m)
        entry = self._assigned.get(vehicle_id)
        if entry is not None:
            if entry[0] == key:
                return entry[1]
            self.release(vehicle_id)
        free = self._free.setdefault(key, [])
        if free:
            body = free.pop()
        elif self._n_bodies < self.config.max_bodies or beyond_cap:
            body = self._create(key)
        else:
            return None  # at the cap: the caller mirrors nearest vehicles first, so the farthest go
        self._assigned[vehicle_id] = (key, body)
        return body

    def release(self, vehicle_id: str) -> None:
        """Park the vehicle's body and return it to its size class's free list (no-op if unknown)."""
        entry = self._assigned.pop(vehicle_id, None)
        if entry is None:
            return
        key, body = entry
        self.park(body)
        self._free.setdefault(key, []).append(body)

    def release_all_except(self, keep: set[str]) -> None:
        for vid in [v for v in self._assigned if v not in keep]:
            self.release(vid)

    def place(self, body: int, x: float, y: float, z: float, yaw_rad: float) -> None:
        p = self._p
        p.resetBasePositionAndOrientation(
            body, (x, y, z), p.getQuaternionFromEuler((0.0, 0.0, yaw_rad)), physicsClientId=self._client
        )

    def set_colour(self, body: int, rgba: tuple[float, float, float, float]) -> None:
        """Recolour chassis and (darker) cabin; applied now if the body is shown, else when shown."""
        self._colour[body] = rgba
        self._apply(body)

    def show(self, body: int, visible: bool) -> None:
        """Draw the body (its colour) or not (alpha 0, skipped by the renderer); no call when unchanged."""
        self._shown[body] = bool(visible)
        self._apply(body)

    def is_shown(self, body: int) -> bool:
        return self._shown.get(body, False)

    def _apply(self, body: int) -> None:
        r, g, b, a = self._colour.get(body, (0.5, 0.5, 0.5, 1.0))
        rgba = (r, g, b, a if self._shown.get(body, False) else 0.0)
        if self._applied.get(body) == rgba:  # changeVisualShape is not free: skip when unchanged
            return
        p = self._p
        p.changeVisualShape(body, -1, shapeIndex=0, rgbaColor=list(rgba), physicsClientId=self._client)
        p.changeVisualShape(
            body, -1, shapeIndex=1, rgbaColor=[CABIN_SHADE * r, CABIN_SHADE * g, CABIN_SHADE * b, rgba[3]],
            physicsClientId=self._client,
        )
        self._applied[body] = rgba

    # ------------------------------------------------------------------ internals
    def park(self, body: int) -> None:
        """Move a body out of every camera's view (far below the ground) and stop drawing it."""
        self._p.resetBasePositionAndOrientation(body, PARK_POSITION, (0, 0, 0, 1), physicsClientId=self._client)
        self.show(body, False)

    def _shape(self, key: SizeKey) -> int:
        shape = self._shapes.get(key)
        if shape is None:
            r = self.config.resolution_m
            parts = car_parts(key[0] * r, key[1] * r, key[2] * r)
            p = self._p
            shape = p.createVisualShapeArray(
                shapeTypes=[p.GEOM_BOX, p.GEOM_BOX],
                halfExtents=[list(h) for h, _ in parts],
                visualFramePositions=[list(c) for _, c in parts],
                physicsClientId=self._client,
            )
            if shape < 0:
                raise RenderError(f"pybullet could not create a car shape of size {key}")
            self._shapes[key] = shape
        return shape

    def _create(self, key: SizeKey) -> int:
        body = self._p.createMultiBody(
            baseMass=0, baseVisualShapeIndex=self._shape(key), basePosition=PARK_POSITION,
            physicsClientId=self._client,
        )
        self._n_bodies += 1
        self._applied[body] = (1.0, 1.0, 1.0, 1.0)  # pybullet's default colour of a new shape
        self.show(body, False)  # created parked
        return body
