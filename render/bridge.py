"""SUMO → pybullet bridge: mirror nearby traffic into a body pool and render equipped cameras.

Modelled on the CARLA–SUMO co-simulation bridge's verbs (spawn / remove / sync / tick / close),
but kinematic only: SUMO owns all motion, pybullet only draws. Each bridge owns its own pybullet
DIRECT client (``client_id``); there is no global client, so several bridges per process work.

SUMO network coordinates (what TraCI positions and sumolib shapes use) are shifted by one origin,
the centre of the net's bounding box, so pybullet's float32 maths keeps centimetres on big nets.
:meth:`Bridge.to_local` is the single place that shift happens, for the scene and the vehicles.

The ego vehicle is hidden in its own cameras, but other equipped vehicles see it.

Culling (``BridgeConfig.cull``, on by default): before an ego's cameras are drawn, every car body and
scene tile none of them can see is switched off (alpha 0; TinyRenderer skips such a
shape, whereas an opaque one out of view costs nearly as much as one in view). A body is kept if its
bounding circle meets the rig's frustums projected onto the ground: one wedge that holds every
camera's (each as wide as its frustum's widest ground bearing and as long as the distance to its far
plane's corners), so a rig is switched once, not per camera. Culling never changes a pixel (tested
against ``cull=False``); only what changed since the last ego is switched (one ``changeVisualShape``
call each, a microsecond to a few: pybullet's cost grows with the bodies in the world).
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from render.camera import CameraConfig, CameraMount, CameraRig, camera_mounts
from render.errors import RenderError
from render.pool import BodyPool, PoolConfig
from render.poses import VehicleState
from render.scene import NetGeometry, NetLayout, SceneBody, SceneStyle, build_scene, net_geometry


@dataclass(frozen=True, kw_only=True)
class BridgeConfig:
    """Cameras, pool, scene style and how far from an equipped vehicle traffic is mirrored.

    The bridge has no randomness, so it takes no seed: same net + same states ⇒ same pixels.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    pool: PoolConfig = field(default_factory=PoolConfig)
    style: SceneStyle = field(default_factory=SceneStyle)
    range_m: float = 100.0
    cull: bool = True  # switch off what no camera can see before each render (same pixels, less work)
    scene_tile_m: float = 200.0  # the scene is cut into tiles of this side for culling

    def __post_init__(self) -> None:
        if self.range_m <= 0:
            raise RenderError(f"BridgeConfig.range_m must be > 0, got {self.range_m}")
        if not (math.isfinite(self.scene_tile_m) and self.scene_tile_m > 0):
            raise RenderError(f"BridgeConfig.scene_tile_m must be > 0, got {self.scene_tile_m}")


def visible_circles(centres: np.ndarray, radii: np.ndarray, eye_xy: tuple[float, float], yaw_rad: float, *,
                    half_angle_rad: float, reach_m: float) -> np.ndarray:
    """Which circles (``centres`` [N, 2], ``radii`` [N], local frame) meet a camera's ground wedge.

    The wedge has its apex at the eye, points along ``yaw_rad`` with ``half_angle_rad`` to either side
    (``>= pi/2``: no angular test) and ends ``reach_m`` away. A circle seen from the apex spans
    ``asin(r / d)`` either side of its centre's bearing, so it meets the wedge iff that span overlaps
    the wedge's and its near edge is within reach. Conservative for a 3-D frustum: kept may be unseen.
    """
    d = np.asarray(centres, dtype=np.float64).reshape(-1, 2) - np.asarray(eye_xy, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    dist = np.hypot(d[:, 0], d[:, 1])
    keep = dist - r <= reach_m
    if half_angle_rad < math.pi / 2:
        off = np.abs(np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - yaw_rad))))
        span = np.arcsin(np.clip(r / np.maximum(dist, 1e-12), 0.0, 1.0))
        keep &= (dist <= r) | (off <= half_angle_rad + span)
    return keep


def distance_to_nearest(states: list[VehicleState], equipped: list[VehicleState]) -> np.ndarray:
    """Each state's centre distance to the nearest of ``equipped`` (non-empty): what
    :meth:`Bridge.sync` mirrors by (``<= range_m``), and what a render worker's caller filters by."""
    xy = np.array([s.centre_xy for s in states], dtype=np.float64).reshape(-1, 2)
    exy = np.array([s.centre_xy for s in equipped], dtype=np.float64).reshape(-1, 2)
    return np.min(np.linalg.norm(xy[:, None, :] - exy[None, :, :], axis=2), axis=1)


def camera_wedge(camera: CameraConfig) -> tuple[float, float]:
    """(half-angle on the ground, reach) of one camera's frustum, projected onto the ground plane.

    A ray ``(x, y, 1)`` in camera coordinates (``|x| <= tan(h/2)``, ``|y| <= tan(v/2)``) is
    ``atan2(x, cos p - y sin p)`` off the camera's heading for pitch ``p``; the far plane's
    corners are ``far_m * sqrt(1 + tan²(v/2) + tan²(h/2))`` from the eye. A denominator <= 0
    (a camera looking steeply down) gives no angular bound (pi).
    """
    tv = math.tan(math.radians(camera.fov_deg) / 2)
    th = tv * camera.width_px / camera.height_px
    pitch = math.radians(camera.pitch_deg)
    denominator = math.cos(pitch) - tv * abs(math.sin(pitch))
    half = math.atan2(th, denominator) + math.radians(1.0) if denominator > 0 else math.pi
    return half, camera.far_m * math.sqrt(1 + tv * tv + th * th) + 1.0


@dataclass
class _Mirror:
    """The mirrored cars as arrays (for culling without a Python loop per car and camera)."""

    ids: np.ndarray  # object: vehicle ids
    bodies: np.ndarray  # int64: pool body, -1 for none
    xy: np.ndarray  # [N, 2] local centres
    radius: np.ndarray  # [N] half footprint diagonals
    shown: np.ndarray  # bool: what the pool draws now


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
            self._scene: list[SceneBody] = build_scene(
                self._local_geometry(geometry), client=self._client,
                tile_m=self.config.scene_tile_m if self.config.cull else None)
            self.pool = BodyPool(self._client, self.config.pool)
        except BaseException:
            pybullet.disconnect(physicsClientId=self._client)
            self._client = None
            raise
        self.scene_bodies = [t.body for t in self._scene]
        self._scene_xy = np.array([t.centre_xy for t in self._scene], dtype=np.float64).reshape(-1, 2)
        self._scene_r = np.array([t.radius_m for t in self._scene], dtype=np.float64)
        self._scene_shown = np.ones(len(self._scene), dtype=bool)
        self._half_angle, self._reach_m = camera_wedge(self.config.camera)
        self.culled = 0  # bodies (cars and scene tiles) switched off in the last render
        self._states: dict[str, VehicleState] = {}
        # Vehicles whose body has not been moved to their latest state. A body is moved only when a
        # camera is about to draw it: most mirrored cars are culled from every view, and their poses
        # would be written each frame for nothing.
        self._stale: set[str] = set()
        self._mirror: _Mirror | None = None  # the mirrored cars as arrays, rebuilt after a change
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
        equipped vehicle is always drawn). Its body takes the new pose when a camera next draws it."""
        self._check_open()
        vid = state.vehicle_id
        old_body, old = self.pool.body_of(vid), self._states.get(vid)
        body = self.pool.acquire(vid, state.length_m, state.width_m, state.height_m, beyond_cap=equipped)
        if body is None:
            self._states.pop(vid, None)
            self._stale.discard(vid)
            return False
        if body != old_body or old is None or old.color != state.color:
            r, g, b = (min(max(int(c), 0), 255) / 255.0 for c in state.color[:3])
            self.pool.set_colour(body, (r, g, b, 1.0))  # drawn from the next render on, if a camera can see it
        self._states[vid] = state
        self._stale.add(vid)
        self._mirror = None
        return True

    def remove(self, vehicle_id: str) -> None:
        """Stop mirroring a vehicle; its body is parked for reuse (no-op when not mirrored)."""
        self._check_open()
        self.pool.release(vehicle_id)
        self._states.pop(vehicle_id, None)
        self._stale.discard(vehicle_id)
        self._mirror = None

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
            dist = distance_to_nearest(states, equipped)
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
        cars = self._mirrored_arrays()
        is_ego = cars.ids == ego_id
        want = ~is_ego
        scene_want = np.ones(len(self._scene), dtype=bool)
        if self.config.cull:
            wedge = self._rig_wedge(s, (x, y))
            want &= visible_circles(cars.xy, cars.radius, **wedge)
            scene_want = visible_circles(self._scene_xy, self._scene_r, **wedge)
        self._place_stale(cars, want)
        self._switch(cars, want, scene_want)
        self.culled = int((~want).sum() - is_ego.sum() + (~scene_want).sum())
        return self.rig.render(x, y, s.yaw_rad, s.length_m, s.width_m, s.height_m, self._ground_z)

    def _rig_wedge(self, s: VehicleState, centre: tuple[float, float]) -> dict[str, object]:
        """One ground wedge holding every camera's (:func:`camera_wedge`): the rig's cameras are culled
        together, so switching happens once per ego, not per camera.

        Its apex sits ``b`` behind the vehicle centre, far enough that every eye (at most ``r`` from
        the centre) lies inside it: ``b = r + r / tan(half)``; a cone containing another's apex and
        directions contains that cone. Its reach adds the distance from the apex to the farthest eye.
        """
        mounts = camera_mounts(s.length_m, s.width_m, s.height_m, self.config.camera).values()
        r = max(math.hypot(m.x_m, m.y_m) for m in mounts)
        half = max(abs(m.yaw_rad) for m in mounts) + self._half_angle
        back = r + r / math.tan(half) if half < math.pi / 2 else 0.0
        c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        return {"eye_xy": (centre[0] - back * c, centre[1] - back * sn), "yaw_rad": s.yaw_rad,
                "half_angle_rad": half, "reach_m": self._reach_m + r + back}

    def _mirrored_arrays(self) -> _Mirror:
        if self._mirror is None:
            ids = list(self._states)
            states = [self._states[v] for v in ids]
            bodies = [self.pool.body_of(v) for v in ids]
            self._mirror = _Mirror(
                ids=np.array(ids, dtype=object),
                bodies=np.array([-1 if b is None else b for b in bodies], dtype=np.int64),
                xy=np.array([self.to_local(*st.centre_xy) for st in states], dtype=np.float64).reshape(-1, 2),
                radius=np.array([0.5 * np.hypot(st.length_m, st.width_m) for st in states], dtype=np.float64),
                shown=np.array([b is not None and self.pool.is_shown(b) for b in bodies], dtype=bool))
        return self._mirror

    def _place_stale(self, cars: _Mirror, want: np.ndarray) -> None:
        """Move the bodies about to be drawn to their vehicles' latest states (see ``_stale``)."""
        if not self._stale:
            return
        for i in np.flatnonzero(want & (cars.bodies >= 0)).tolist():
            vid = cars.ids[i]
            if vid in self._stale:
                st = self._states[vid]
                self.pool.place(int(cars.bodies[i]), float(cars.xy[i, 0]), float(cars.xy[i, 1]), self._ground_z,
                                st.yaw_rad)
                self._stale.discard(vid)

    def _switch(self, cars: _Mirror, want: np.ndarray, scene_want: np.ndarray) -> None:
        """Switch cars and scene tiles on or off as wanted; only the changes cost a (pybullet) call."""
        for i in np.flatnonzero((want != cars.shown) & (cars.bodies >= 0)).tolist():
            self.pool.show(int(cars.bodies[i]), bool(want[i]))
            cars.shown[i] = want[i]
        for i in np.flatnonzero(scene_want != self._scene_shown).tolist():
            t = self._scene[i]
            rgba = list(t.rgba) if scene_want[i] else [*t.rgba[:3], 0.0]
            self._p.changeVisualShape(t.body, -1, rgbaColor=rgba, physicsClientId=self._client)
        self._scene_shown = scene_want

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
        self._stale.clear()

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
