"""Rendering benchmark (``risk-plugin bench`` figures) and the bridge's memory soak.

Both drive the bridge with :class:`SyntheticTraffic` (vehicles moving along the lanes of a real
SUMO net, no SUMO process) so they measure the renderer alone.

Figures, per image size (32, 64, 128) and traffic (2, 30 vehicles), 3 cameras, TinyRenderer, the
same traffic fed to two bridges side by side, one culling (the default) and one not:

- ``frames_per_s``: ego frames (all 3 cameras) per second for our full ``sync`` + ``render``, culled;
- ``frames_per_s_no_cull`` and ``cull_speedup`` (unculled time over culled time; same pixels);
- ``overhead_ratio``: the unculled bridge's time over the time of bare ``pybullet.getCameraImage``
  calls with the same view/projection matrices in the same scene — what the bridge costs on top of
  pybullet.

Timings are medians over ``repeats`` after a warm-up, ours and bare interleaved in one process.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.bridge import Bridge, BridgeConfig
from render.camera import CameraConfig
from render.poses import VehicleState, centre_to_front, yaw_to_sumo_angle
from risk_plugin.sim.net import read_net_layout

EGO_ID = "ego"

# (type, length, width, height, weight) of the synthetic fleet: a few size classes, as in SUMO.
_FLEET = (
    ("passenger", 4.5, 1.8, 1.5, 0.7),
    ("truck", 7.1, 2.4, 2.4, 0.1),
    ("bus", 12.0, 2.5, 3.4, 0.1),
    ("motorcycle", 2.2, 0.9, 1.5, 0.1),
)
_COLOURS = ((220, 30, 30, 255), (30, 60, 220, 255), (240, 240, 240, 255), (20, 20, 20, 255), (200, 120, 30, 255))


def default_net_path() -> Path:
    """The shipped four-way intersection net."""
    here = Path(__file__).resolve().parent.parent / "sumo_nets" / "intersection.net.xml"
    if here.is_file():
        return here
    from importlib.resources import files

    return Path(str(files("sumo_nets") / "intersection.net.xml"))


@dataclass
class _Mover:
    vehicle_id: str
    path: np.ndarray  # (n, 2) polyline
    cum: np.ndarray  # arc length at each vertex
    s_m: float
    speed_mps: float
    dims: tuple[float, float, float]
    type_id: str
    colour: tuple[int, int, int, int]
    loop: bool = False

    def state(self) -> VehicleState:
        s = min(self.s_m, self.cum[-1])
        x = float(np.interp(s, self.cum, self.path[:, 0]))
        y = float(np.interp(s, self.cum, self.path[:, 1]))
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.path) - 2))
        dx, dy = self.path[i + 1] - self.path[i]
        angle = yaw_to_sumo_angle(math.atan2(dy, dx))
        length, width, height = self.dims
        fx, fy = centre_to_front(x, y, angle, length)  # path point = footprint centre
        return VehicleState(self.vehicle_id, fx, fy, angle, length, width, height, self.speed_mps, 0.0,
                            self.colour, self.type_id)


class SyntheticTraffic:
    """Vehicles driving along a net's lanes at constant speed; each leaves at its lane's end and a
    new vehicle (new id) enters at a random lane start, so ids and size classes churn like SUMO.

    The ego loops on ``ego_lane`` (default: ``W2C_0`` when present, else the longest lane).
    """

    def __init__(self, net_path: str | Path, n_vehicles: int, *, seed: int, ego_lane: str | None = None) -> None:
        import sumolib

        if n_vehicles < 1:
            raise ValueError("n_vehicles must be >= 1 (the ego)")
        net = sumolib.net.readNet(str(net_path))
        lanes = [la for e in net.getEdges() if e.getFunction() == "" for la in e.getLanes()]
        self._paths: list[tuple[str, np.ndarray, np.ndarray]] = []
        for lane in lanes:
            pts = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            if cum[-1] > 1.0:
                self._paths.append((lane.getID(), pts, cum))
        if not self._paths:
            raise ValueError(f"{net_path} has no drivable lanes")
        self._rng = np.random.default_rng(seed)
        self._next_id = 0
        by_id = {lid: (pts, cum) for lid, pts, cum in self._paths}
        if ego_lane is None:
            ego_lane = "W2C_0" if "W2C_0" in by_id else max(self._paths, key=lambda t: t[2][-1])[0]
        pts, cum = by_id[ego_lane]
        self.ego = _Mover(EGO_ID, pts, cum, 0.6 * cum[-1], 10.0, (4.5, 1.8, 1.5), "passenger",
                          (255, 255, 0, 255), loop=True)
        self.others = [self._new(at_start=False) for _ in range(n_vehicles - 1)]
        self.entered = len(self.others)

    def _new(self, *, at_start: bool) -> _Mover:
        _, pts, cum = self._paths[int(self._rng.integers(len(self._paths)))]
        weights = np.array([f[4] for f in _FLEET])
        type_id, length, width, height, _ = _FLEET[int(self._rng.choice(len(_FLEET), p=weights / weights.sum()))]
        vid = f"veh{self._next_id}"
        self._next_id += 1
        s = 0.0 if at_start else float(self._rng.uniform(0.0, cum[-1]))
        colour = _COLOURS[int(self._rng.integers(len(_COLOURS)))]
        return _Mover(vid, pts, cum, s, float(self._rng.uniform(6.0, 14.0)), (length, width, height), type_id, colour)

    def states(self) -> list[VehicleState]:
        return [self.ego.state()] + [m.state() for m in self.others]

    def step(self, dt_s: float) -> list[VehicleState]:
        """Advance every vehicle by ``dt_s``; vehicles past their lane's end are replaced."""
        for m in [self.ego, *self.others]:
            m.s_m += m.speed_mps * dt_s
        if self.ego.s_m > self.ego.cum[-1]:
            self.ego.s_m -= self.ego.cum[-1]
        for i, m in enumerate(self.others):
            if m.s_m > m.cum[-1]:
                self.others[i] = self._new(at_start=True)
                self.entered += 1
        return self.states()


def _bench_one(image_size: int, n_vehicles: int, *, repeats: int, iters: int, net: Path) -> list[dict]:
    from contextlib import ExitStack

    from render._pybullet import load

    p = load()

    cam = CameraConfig(width_px=image_size, height_px=image_size)
    traffic = SyntheticTraffic(net, n_vehicles, seed=0)
    dt = 0.05
    layout = read_net_layout(net)
    with ExitStack() as stack:
        # every synthetic vehicle is mirrored; one bridge culls, one draws everything (as before culling)
        culled = stack.enter_context(Bridge(layout, BridgeConfig(camera=cam, range_m=1000.0, cull=True)))
        full = stack.enter_context(Bridge(layout, BridgeConfig(camera=cam, range_m=1000.0, cull=False)))
        states = traffic.step(dt)

        def ours(bridge: Bridge) -> float:
            t0 = time.perf_counter()
            bridge.sync(states, [EGO_ID])
            bridge.render(EGO_ID)
            return time.perf_counter() - t0

        def bare() -> float:  # getCameraImage alone in the unculled world, the ego switched off as in ours
            s = traffic.ego.state()
            x, y = full.to_local(*s.centre_xy)
            views = full.rig.view_matrices(x, y, s.yaw_rad, s.length_m, s.width_m, s.height_m, full.config.style.road_z_m)
            t0 = time.perf_counter()
            for view in views.values():
                p.getCameraImage(image_size, image_size, view, full.rig.projection_matrix, renderer=p.ER_TINY_RENDERER,
                                 flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, physicsClientId=full.client_id)
            return time.perf_counter() - t0

        for _ in range(5):  # warm-up: shape caches, pool growth, allocator
            ours(culled)
            ours(full)
            bare()
            states = traffic.step(dt)
        t_cull, t_full, t_bare = [], [], []
        for _ in range(repeats):
            a = b = c = 0.0
            for _ in range(iters):
                states = traffic.step(dt)
                a += ours(culled)
                b += ours(full)
                c += bare()
            t_cull.append(a / iters)
            t_full.append(b / iters)
            t_bare.append(c / iters)
    t_cull_a, t_full_a, t_bare_a = np.array(t_cull), np.array(t_full), np.array(t_bare)
    context = {"cameras": len(cam.cameras), "image_size": image_size, "vehicles": n_vehicles, "net": net.name,
               "renderer": "tiny", "repeats": repeats, "iters_per_repeat": iters}
    return [
        {"bench": "render", "figure": "frames_per_s", "value": float(1.0 / np.median(t_cull_a)),
         "unit": "frames/s", "cull": True, **context},
        {"bench": "render", "figure": "frames_per_s_no_cull", "value": float(1.0 / np.median(t_full_a)),
         "unit": "frames/s", "cull": False, **context},
        {"bench": "render", "figure": "cull_speedup", "value": float(np.median(t_full_a / t_cull_a)),
         "unit": "ratio", **context},
        {"bench": "render", "figure": "overhead_ratio", "value": float(np.median(t_full_a / t_bare_a)),
         "unit": "ratio", "bare_frames_per_s": float(1.0 / np.median(t_bare_a)), "cull": False, **context},
    ]


def bench_render(*, repeats: int = 5, iters: int = 20, net_path: str | Path | None = None,
                 sizes: tuple[int, ...] = (32, 64, 128), vehicles: tuple[int, ...] = (2, 30)) -> list[dict]:
    """The render figures (see the module docstring) as JSON-able dicts, one per figure."""
    net = Path(net_path) if net_path is not None else default_net_path()
    out: list[dict] = []
    for image_size in sizes:
        for n_vehicles in vehicles:
            out.extend(_bench_one(image_size, n_vehicles, repeats=repeats, iters=iters, net=net))
    return out


def soak(n_steps: int, *, vehicles: int = 30, render_every: int = 1, image_size: int = 32, seed: int = 0,
         net_path: str | Path | None = None) -> dict:
    """Run ``n_steps`` syncs with traffic entering and leaving; report body counts and RSS.

    Bodies must stay bounded (the pool reuses them) and RSS must plateau; the ego's cameras are
    rendered every ``render_every`` steps so the renderer is soaked too.
    """
    import psutil

    proc = psutil.Process()
    net = Path(net_path) if net_path is not None else default_net_path()
    cfg = BridgeConfig(camera=CameraConfig(width_px=image_size, height_px=image_size))
    traffic = SyntheticTraffic(net, vehicles, seed=seed)
    dt = 0.05
    rss: dict[str, float] = {}
    t0 = time.perf_counter()
    with Bridge(read_net_layout(net), cfg) as bridge:
        bridge.sync(traffic.states(), [EGO_ID])
        bodies_start = bodies_max = bridge.n_bodies
        rss["start"] = proc.memory_info().rss / 2**20
        renders = last_growth_step = 0
        for step in range(1, n_steps + 1):
            bridge.sync(traffic.step(dt), [EGO_ID])
            if render_every and step % render_every == 0:
                bridge.render(EGO_ID)
                renders += 1
            if bridge.n_bodies > bodies_max:
                bodies_max, last_growth_step = bridge.n_bodies, step
            if step == max(1, n_steps // 10):
                rss["tenth"] = proc.memory_info().rss / 2**20
        bodies_end = bridge.n_bodies
        pool_bodies = bridge.pool.n_bodies
        rss["end"] = proc.memory_info().rss / 2**20  # before close: disconnecting frees the world
    return {
        "steps": n_steps, "vehicles": vehicles, "vehicle_ids_seen": traffic.entered + 1, "renders": renders,
        "bodies_start": bodies_start, "bodies_max": bodies_max, "bodies_end": bodies_end, "pool_bodies": pool_bodies,
        "last_growth_step": last_growth_step,
        "rss_start_mb": round(rss["start"], 1), "rss_after_10pct_mb": round(rss.get("tenth", rss["start"]), 1),
        "rss_end_mb": round(rss["end"], 1), "wall_s": round(time.perf_counter() - t0, 1),
    }
