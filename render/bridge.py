"""SUMO → pybullet bridge: mirror nearby traffic into a body pool and render equipped cameras.

Modelled on the CARLA–SUMO co-simulation bridge's verbs (spawn / remove / sync / tick / close),
but kinematic only: SUMO owns all motion, pybullet only draws. Each bridge owns its own pybullet
DIRECT client (``client_id``); there is no global client, so several bridges per process work.

SUMO network coordinates (what TraCI positions and sumolib shapes use) are shifted by one origin,
the centre of the net's bounding box, so pybullet's float32 maths keeps centimetres on big nets.
:meth:`Bridge.to_local` is the single place that shift happens, for the scene and the vehicles.

The ego vehicle is hidden in its own cameras (its body is parked for the duration of its own
render), but other equipped vehicles see it.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from render.camera import CameraConfig, CameraMount, CameraRig, camera_mounts
from render.errors import RenderError
from render.pool import BodyPool, PoolConfig
from render.poses import VehicleState
from render.scene import NetGeometry, NetLayout, SceneStyle, build_scene, net_geometry


@dataclass(frozen=True, kw_only=True)
class BridgeConfig:
    """Cameras, pool, scene style and how far from an equipped vehicle traffic is mirrored.

    The bridge has no randomness, so it takes no seed: same net + same states ⇒ same pixels.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    pool: PoolConfig = field(default_factory=PoolConfig)
    style: SceneStyle = field(default_factory=SceneStyle)
    range_m: float = 100.0

    def __post_init__(self) -> None:
        if self.range_m <= 0:
            raise RenderError(f"BridgeConfig.range_m must be > 0, got {self.range_m}")


class Bridge:
    """One pybullet world for one SUMO net; see the module docstring. Use as a context manager."""

    def __init__(self, net: NetLayout, config: BridgeConfig | None = None) -> None:
        from render._pybullet import load

        pybullet = load()

        self._p = pybullet
        self.config = config or BridgeConfig()
        geometry = net_geometry(net, self.config.style)  # fails before any client exists
        self.net_path = net.path
        self.origin_xy: tuple[float, float] = geometry.centre_xy
        self._ground_z = self.config.style.road_z_m
        self._client: int | None = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise RenderError("pybullet could not start a DIRECT client")
        try:
            # The rig first: a renderer plugin (EGL) only sees shapes created after it is loaded.
            self.rig = CameraRig(self._client, self.config.camera)
            self.scene_bodies = build_scene(self._local_geometry(geometry), client=self._client)
            self.pool = BodyPool(self._client, self.config.pool)
        except BaseException:
            pybullet.disconnect(physicsClientId=self._client)
            self._client = None
            raise
        self._states: dict[str, VehicleState] = {}
        self.dropped = 0  # vehicles in range that did not fit in the pool, over the last sync

    # -------------------------------------------------------------------- coordinates
    def to_local(self, x: float, y: float) -> tuple[float, float]:
        """SUMO net coordinates → pybullet world coordinates (the only place the origin shift lives)."""
        return (x - self.origin_xy[0], y - self.origin_xy[1])

    def _local_geometry(self, geometry: NetGeometry) -> NetGeometry:
        dx, dy = self.to_local(0.0, 0.0)
        return geometry.translated(dx, dy)

    # -------------------------------------------------------------------- properties
    @property
    def client_id(self) -> int:
        if self._client is None:
            raise RenderError("bridge is closed")
        return self._client

    @property
    def n_bodies(self) -> int:
        """Bodies in this pybullet world (scene + pool); bounded, whatever traffic comes and goes."""
        return self._p.getNumBodies(physicsClientId=self.client_id)

    @property
    def mirrored_ids(self) -> set[str]:
        return set(self._states)

    def camera_mounts(self, vehicle_id: str) -> dict[str, CameraMount]:
        """Camera poses (vehicle frame) of a mirrored vehicle, for recording beside its images."""
        s = self._state(vehicle_id)
        return camera_mounts(s.length_m, s.width_m, s.height_m, self.config.camera)

    # -------------------------------------------------------------------- verbs
    def spawn(self, state: VehicleState, *, equipped: bool = False) -> bool:
        """Mirror (or move) one vehicle; False when the pool is full and it was not drawn (an
        equipped vehicle is always drawn)."""
        self._check_open()
        body = self.pool.acquire(state.vehicle_id, state.length_m, state.width_m, state.height_m,
                                 beyond_cap=equipped)
        if body is None:
            self._states.pop(state.vehicle_id, None)
            return False
        x, y = self.to_local(*state.centre_xy)
        self.pool.place(body, x, y, self._ground_z, state.yaw_rad)
        r, g, b = (min(max(int(c), 0), 255) / 255.0 for c in state.color[:3])
        self.pool.set_colour(body, (r, g, b, 1.0))
        self._states[state.vehicle_id] = state
        return True

    def remove(self, vehicle_id: str) -> None:
        """Stop mirroring a vehicle; its body is parked for reuse (no-op when not mirrored)."""
        self._check_open()
        self.pool.release(vehicle_id)
        self._states.pop(vehicle_id, None)

    def sync(self, states: Iterable[VehicleState], equipped_ids: Iterable[str]) -> set[str]:
        """Mirror every vehicle within ``range_m`` of an equipped vehicle; drop the rest.

        Nearest vehicles are placed first, so a full pool drops the farthest ones (counted in
        ``dropped``). Equipped ids absent from ``states`` are ignored. Returns the mirrored ids.
        """
        self._check_open()
        states = list(states)
        by_id = {s.vehicle_id: s for s in states}
        equipped = [by_id[e] for e in dict.fromkeys(equipped_ids) if e in by_id]
        keep: list[VehicleState] = []
        if equipped and states:
            xy = np.array([s.centre_xy for s in states], dtype=np.float64)
            exy = np.array([s.centre_xy for s in equipped], dtype=np.float64)
            dist = np.min(np.linalg.norm(xy[:, None, :] - exy[None, :, :], axis=2), axis=1)
            order = np.argsort(dist, kind="stable")
            keep = [states[i] for i in order if dist[i] <= self.config.range_m]
        # The pool holds at most max_bodies: vehicles past that rank would only keep bodies that
        # nearer ones (a newly equipped vehicle among them) need, so they are dropped first.
        cap = self.pool.config.max_bodies
        self.dropped = max(0, len(keep) - cap)
        equipped_ids_set = {s.vehicle_id for s in equipped}
        keep = keep[:cap] + [s for s in keep[cap:] if s.vehicle_id in equipped_ids_set]
        keep_ids = {s.vehicle_id for s in keep}
        for vid in [v for v in self._states if v not in keep_ids]:
            self.remove(vid)
        self.dropped += sum(0 if self.spawn(s, equipped=s.vehicle_id in equipped_ids_set) else 1 for s in keep)
        return set(self._states)

    def render(self, ego_id: str) -> dict[str, np.ndarray]:
        """{camera name: H×W×3 uint8 RGB} from the mirrored vehicle ``ego_id`` (hidden in its own view)."""
        s = self._state(ego_id)
        x, y = self.to_local(*s.centre_xy)
        body = self.pool.body_of(ego_id)
        if body is not None:
            self.pool.park(body)
        try:
            return self.rig.render(x, y, s.yaw_rad, s.length_m, s.width_m, s.height_m, self._ground_z)
        finally:
            if body is not None:
                self.pool.place(body, x, y, self._ground_z, s.yaw_rad)

    def tick(self, states: Iterable[VehicleState], equipped_ids: Iterable[str]) -> dict[str, dict[str, np.ndarray]]:
        """One co-simulation step: :meth:`sync`, then render every equipped vehicle that is mirrored."""
        equipped = list(dict.fromkeys(equipped_ids))
        mirrored = self.sync(states, equipped)
        return {e: self.render(e) for e in equipped if e in mirrored}

    def close(self) -> None:
        """Disconnect this bridge's pybullet client (idempotent)."""
        if self._client is None:
            return
        self.rig.close()
        self._p.disconnect(physicsClientId=self._client)
        self._client = None
        self._states.clear()

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------------- internals
    def _check_open(self) -> None:
        if self._client is None:
            raise RenderError("bridge is closed")

    def _state(self, vehicle_id: str) -> VehicleState:
        self._check_open()
        try:
            return self._states[vehicle_id]
        except KeyError:
            raise RenderError(f"vehicle {vehicle_id!r} is not mirrored (not in the last sync, or out of range)") from None
