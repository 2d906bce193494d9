"""The one frame loop: the pair search against brute force and hand-placed boxes, frames at 20 Hz
whatever the SUMO step, and recording and serving seeing the very same inputs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from render.poses import VehicleState, centre_to_front
from risk_plugin.sim.frames import FRAME_PERIOD_S, FrameLoop, RecordConfig, open_bridge, sumo_action
from risk_plugin.sim.geometry import NearestSearch, box_distance, state_box
from risk_plugin.sim.session import SessionConfig, SumoSession


def _car(vid: str, cx: float, cy: float, angle_deg: float = 90.0, length: float = 4.0, width: float = 2.0):
    fx, fy = centre_to_front(cx, cy, angle_deg, length)
    return VehicleState(vid, fx, fy, angle_deg, length, width, 1.5, 0.0, 0.0, (255, 0, 0, 255))


def test_nearest_search_by_hand():
    """Three eastbound 4 m × 2 m cars on one line: centres 0, 10 and 14.5 m → gaps 6 m and 0.5 m;
    a fourth car overlapping the first by 1 m gives distance 0."""
    cars = [_car("a", 0, 0), _car("b", 10, 0), _car("c", 14.5, 0), _car("d", 0, 1.0)]
    s = NearestSearch(cars)
    assert s.nearest("a") == (0.0, "d")
    d, who = s.nearest("b")
    assert who == "c" and d == pytest.approx(0.5)
    assert s.nearest("c") == (pytest.approx(0.5), "b")
    assert NearestSearch([cars[0]]).nearest("a") == (math.inf, None)


def test_nearest_search_equals_brute_force():
    rng = np.random.default_rng(0)
    cars = [_car(f"v{i}", *rng.uniform(0, 60, 2), rng.uniform(0, 360), rng.uniform(3, 12), rng.uniform(1.6, 2.6))
            for i in range(60)]
    s = NearestSearch(cars)
    for me in cars:
        want = min(box_distance(state_box(me), state_box(o)) for o in cars if o is not me)
        d, who = s.nearest(me.vehicle_id)
        assert d == want
        assert box_distance(state_box(me), state_box(next(o for o in cars if o.vehicle_id == who))) == want
    # all at once: the same answers (and for a set too small for a full first batch)
    ids = [c.vehicle_id for c in cars]
    assert s.nearest_many(ids) == {v: s.nearest(v) for v in ids}
    few = NearestSearch(cars[:5])
    assert few.nearest_many([c.vehicle_id for c in cars[:5]]) == {c.vehicle_id: few.nearest(c.vehicle_id) for c in cars[:5]}


def test_loop_asks_nothing_when_nothing_is_tracked_and_frames_every_kth_step(tmp_path):
    """At a 0.025 s SUMO step the frames are the steps at t = 0.05, 0.10, ... (every 2nd), and the
    Kalman filter advances exactly one frame period per frame."""
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path, step_length_s=0.025)

    class NoCalls:
        def __getattr__(self, name):
            raise AssertionError(f"asked SUMO for {name}")

    assert FrameLoop(NoCalls(), record=None, step_length_s=0.025).tick() is None
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=None, seed=0)) as s:
        loop = FrameLoop(s.sim, record=RecordConfig(cameras=("dash",), image_size=16), step_length_s=0.025)
        frames, first = [], None
        for _ in range(200):
            s.step()
            if first is None and "ab.0" in s.sim.vehicle.getIDList():
                loop.spawn("ab.0", sensor_seed=1)
                first = s.time_s
            tick = loop.tick(observe=False)
            if tick is not None and "ab.0" in tick.vehicles:
                frames.append(tick.vehicles["ab.0"])
                assert tick.frame == round(tick.time_s / FRAME_PERIOD_S)
    times = np.array([f.time_s for f in frames])
    assert len(times) > 50 and np.allclose(np.diff(times), FRAME_PERIOD_S)
    assert np.allclose(times / FRAME_PERIOD_S, np.round(times / FRAME_PERIOD_S))
    assert all(f.images is None and f.action is None for f in frames)  # not observed


@pytest.mark.parametrize(("radar", "road", "conflict"), [(False, False, False), (True, False, False),
                                                         (True, True, False), (True, True, True)],
                         ids=["paper-inputs", "radar", "radar+road", "radar+road+conflict"])
def test_recording_and_serving_see_the_same_inputs(tmp_path, tiny_model_dir, radar, road, conflict):
    """The same vehicle of the same SUMO run, recorded as a traffic episode and served by the
    plugin: identical images, Kalman state (and radar) and action in every frame (one code path)."""
    from risk_plugin.config import to_dict
    from risk_plugin.data.record_traffic import TrafficConfig, TrafficRun, TrafficRunSpec
    from risk_plugin.model import checkpoint
    from risk_plugin.model.dpm import DPM, ModelConfig
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.listener import RiskPlugin
    from risk_plugin.plugin.risklog import RiskLog
    from risk_plugin.sim.equip import EquipPolicy
    from risk_plugin.sim.frames import state_columns
    from risk_plugin.sim.radar import RADAR_COLUMNS, RadarConfig
    from tests.helpers import build_tiny_net

    # with the conflicts, side-road cars also turn left across the main road ab.1 drives (cj -> ja)
    flows = ('<flow id="ab" begin="0" end="600" period="4" from="aj" to="jb" departSpeed="max"/>'
             '<flow id="ba" begin="1" end="600" period="5" from="bj" to="ja" departSpeed="max"/>'
             '<flow id="cb" begin="2" end="600" period="7" from="cj" to="jb" departSpeed="max"/>'
             '<flow id="ca" begin="3" end="600" period="3" from="cj" to="ja" departSpeed="max"/>') if conflict else None
    cfg = build_tiny_net(tmp_path, step_length_s=0.05, flows=flows)
    record = RecordConfig(cameras=("dash",), image_size=32, radar=RadarConfig() if radar else None, road=road,
                          conflict=conflict)
    traffic = TrafficConfig(sumocfg=str(cfg), equip_ids=("ab.1",), end_s=25.0, max_episodes=1)
    episodes = list(TrafficRun(traffic, record, TrafficRunSpec(run=0, seed=5, id_prefix="t")))
    assert len(episodes) == 1
    ep = episodes[0]
    assert ep.state_columns == state_columns(("dash",), radar=radar, road=road, conflict=conflict)
    if radar:  # a model trained on radar data: the plugin gives it a radar of the same config
        cols = state_columns(("dash",), radar=True, road=road, conflict=conflict)
        assert RADAR_COLUMNS == cols[cols.index("radar_range_m"):][:len(RADAR_COLUMNS)]
        assert np.isfinite(ep.state).all() and not np.array_equal(ep.state, ep.state_true)  # measured: noisy
        assert ep.state_true[:, cols.index("radar_count")].max() >= 2  # it really sees the other cars
        if road:  # map facts: exact in both; ab.1 drives the priority road aj -> jb, its route ending on jb
            k = cols.index("junction_dist_m")
            assert np.array_equal(ep.state[:, k:], ep.state_true[:, k:])
            on_aj = ep.state[:, k + 1] == 0.0
            assert ep.state[on_aj, cols.index("link_major")].max() == 1.0
            assert ep.state[:, cols.index("link_yield")].max() == 0.0
        if conflict:  # the side road's left-turners cross ab.1's path and must give way to it
            gap, foe_yields = ep.state[:, cols.index("conflict_gap_s")], ep.state[:, cols.index("conflict_foe_yields")]
            assert gap.min() < 10.0 and foe_yields[gap < 10.0].min() == 1.0
            assert ep.state[:, cols.index("conflict_ego_yields")].max() == 0.0
        tiny_model_dir = tmp_path / "radar_model"
        mcfg = ModelConfig(cameras=("dash",), image_size=32, state_dim=len(cols), action_dim=2, stem_stride=8,
                           filters=4, stem_channels=4, lstm_hidden=8, head_hidden=8)
        checkpoint.save(tiny_model_dir, DPM(mcfg), {"state_columns": list(cols), "radar": to_dict(RadarConfig()),
                                                    **({"road": True} if road else {}),
                                                    **({"conflict": True} if conflict else {})})

    model, meta = checkpoint.load(tiny_model_dir)
    served = {}
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=5)) as s, \
            open_bridge(cfg.with_name("t.net.xml"), record) as bridge:
        log = RiskLog(tmp_path / "r.csv")
        plugin = RiskPlugin(s.sim, model=model, model_meta=meta, bridge=bridge, equip=EquipPolicy(ids=("ab.1",)),
                            config=PluginConfig(samples=2, ttc_baseline=False, seed=5), log=log,
                            step_length_s=0.05)
        while s.time_s < 25.0 - 1e-9:
            s.step()
            plugin.step()
            tr = plugin.tracks.get("ab.1")
            if tr is not None and tr.frames:
                _, images, state_row, action = tr.frames[-1]
                served[round(s.time_s, 6)] = (images, state_row, action)
        log.close(plugin.collisions)
    assert len(served) >= 50
    n = 0
    for i, t in enumerate(ep.time_s):
        if round(float(t), 6) not in served:
            continue
        images, state_row, action = served[round(float(t), 6)]
        assert np.array_equal(images[0], ep.images["dash"][i].transpose(2, 0, 1))
        assert np.array_equal(state_row, ep.state[i])
        assert np.array_equal(action, ep.action[i])
        n += 1
    assert n >= 50


def test_sumo_action_is_desired_speed_and_accelerator_share(tmp_path):
    """On a 13.9 m/s road with speedFactor 1 (sigma 0 deviation), the commanded speed is 13.9 m/s;
    the accelerator is the acceleration as a share of the vType's accel (2.6 m/s² by default)."""
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path, flows='<vType id="c" speedDev="0" accel="2.6"/>'
                                         '<trip id="v" type="c" depart="0" from="aj" to="jb"/>')
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=0)) as s:
        seen = []
        for _ in range(40):
            s.step()
            if "v" in s.sim.vehicle.getIDList():
                st = next(x for x in s.snapshot() if x.vehicle_id == "v")
                seen.append((sumo_action(s.sim, "v", st, s.time_s), st.accel_mps2))
    assert len(seen) > 20 and {round(a[0], 6) for a, _ in seen} == {13.9}
    assert any(0 < pedal < 1 for (_, pedal), _ in seen)  # it really accelerated part-throttle
    for (_, pedal), accel in seen:
        assert pedal == pytest.approx(min(max(accel / 2.6, 0.0), 1.0))


# -- persons are drawn, not sensed --------------------------------------------------------------
WALKER_FLOWS = ('<vType id="c" speedDev="0"/>'
                '<vehicle id="v" type="c" depart="0" departPos="5" departLane="0" departSpeed="0"><route edges="aj jb"/></vehicle>')
WALKER = '<person id="w" depart="0" departPos="14"><walk edges="aj" arrivalPos="20"/></person>'


def _walker_run(directory, *, person: bool) -> list[dict]:
    """v pulls away at aj 5 m (lane 0) while w walks on the same lane from aj 14 m to 20 m; the loop
    (with persons) and a reference bridge synced with the vehicles alone render v's dash camera."""
    from risk_plugin.sim.radar import RADAR_COLUMNS, RadarConfig
    from risk_plugin.sim.session import snapshot_persons
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(directory, flows=WALKER_FLOWS + (WALKER if person else ""))
    record = RecordConfig(cameras=("dash",), image_size=32, radar=RadarConfig())
    frames = []
    with SumoSession(SessionConfig(sumocfg=str(cfg), seed=0)) as s, \
            open_bridge(cfg.with_name("t.net.xml"), record) as bridge, \
            open_bridge(cfg.with_name("t.net.xml"), record) as reference:
        loop = FrameLoop(s.sim, record=record, step_length_s=0.05, bridge=bridge)
        for _ in range(110):  # 5.5 s: w arrives after about 4.6 s
            s.step()
            if "v" not in loop and "v" in s.sim.vehicle.getIDList():
                loop.spawn("v", sensor_seed=1)
            tick = loop.tick()
            if tick is None or "v" not in tick.vehicles:
                continue
            f = tick.vehicles["v"]
            reference.sync(tick.states, ["v"])  # what the cameras drew before persons were drawn
            walking = "w" in s.sim.person.getIDList()
            frames.append({"t": tick.time_s, "state": f.state, "image": f.images["dash"],
                           "without": reference.render("v")["dash"], "mirrored": bridge.mirrored_ids,
                           "w": s.sim.person.getPosition("w") if walking else None,
                           "persons": snapshot_persons(s.sim), "ids": [x.vehicle_id for x in tick.states],
                           "radar_count": f.radar_true[RADAR_COLUMNS.index("radar_count")],
                           "contact": loop.contact("v").distance_m})
    return frames


def _in_dash_camera(state: VehicleState, xy: tuple[float, float], height_m: float) -> tuple[float, float, float, float]:
    """(forward m, column, top row, bottom row) of an upright box of ``height_m`` at ``xy`` in v's dash camera,
    by hand: the camera sits 0.35 L behind v's front at 0.8 H (1.2 m for SUMO's 1.5 m car) pitched 2 deg down,
    60 deg field of view over 32 px (f = 16 / tan 30 = 27.7 px); pixel centres at index + 0.5."""
    heading = math.radians(90.0 - state.angle_deg)  # SUMO's angle: clockwise from north
    ex = state.x_front_m - 0.35 * state.length_m * math.cos(heading)
    ey = state.y_front_m - 0.35 * state.length_m * math.sin(heading)
    dx, dy = xy[0] - ex, xy[1] - ey
    forward = dx * math.cos(heading) + dy * math.sin(heading)
    right = dx * math.sin(heading) - dy * math.cos(heading)
    f, eye_z, pitch = 16 / math.tan(math.radians(30)), 0.8 * state.height_m, math.radians(-2.0)

    def row(z: float) -> float:
        return 16 - f * math.tan(math.atan2(z - eye_z, forward) - pitch) - 0.5

    return forward, 16 + f * right / forward - 0.5, row(height_m), row(0.0)


def test_a_walking_person_is_drawn_where_it_stands_and_only_drawn(tmp_path):
    frames = _walker_run(tmp_path, person=True)
    assert len(frames) >= 100 and frames[0]["t"] == pytest.approx(0.05)
    ahead = behind = gone = 0
    for fr in frames:
        # the radar, the contacts and the frame's states see vehicles only: v is alone on the road
        assert fr["ids"] == ["v"] and fr["radar_count"] == 0 and fr["contact"] == math.inf
        changed = np.any(fr["image"] != fr["without"], axis=2)
        if fr["w"] is None:  # arrived: no longer mirrored, nothing drawn
            assert fr["mirrored"] == {"v"} and fr["persons"] == [] and not changed.any()
            gone += 1
            continue
        assert fr["mirrored"] == {"v", "person:w"}  # within range_m, seen by a camera or not
        (p,) = fr["persons"]
        assert (p.x_front_m, p.y_front_m) == pytest.approx(fr["w"])
        forward, column, top, bottom = _in_dash_camera(fr["state"], fr["w"], p.height_m)
        if forward < 0.0:  # v has passed w: behind the camera, mirrored but not in the picture
            assert not changed.any()
            behind += 1
        elif forward > 3.0:  # fully in view: a yellow (255, 255, 0) figure where the pinhole puts it
            rows, cols = np.nonzero(changed)
            assert len(cols) >= 4
            assert abs(cols.mean() - column) <= 1.5, (fr["t"], cols.mean(), column)
            assert abs(rows.min() - top) <= 1.5 and abs(rows.max() - bottom) <= 1.5, (fr["t"], rows, top, bottom)
            r, g, b = (fr["image"][changed][:, k].astype(int) for k in range(3))
            assert (r == g).all() and (b == 0).all() and (r > 60).all()
            ahead += 1
    assert ahead >= 40 and behind >= 5 and gone >= 15  # every phase seen


def test_without_persons_the_pictures_are_the_vehicles_alone(tmp_path):
    frames = _walker_run(tmp_path, person=False)
    assert len(frames) >= 100
    for fr in frames:
        assert fr["persons"] == [] and fr["mirrored"] == {"v"}
        assert np.array_equal(fr["image"], fr["without"])
    # and with a person, v itself moves exactly as it does without one (SUMO lets it pass on the lane)
    with_person = _walker_run(tmp_path / "with", person=True)
    assert [fr["state"] for fr in with_person[:len(frames)]] == [fr["state"] for fr in frames]


def test_a_render_worker_draws_the_urgent_vehicles_first_and_the_loop_gets_the_same_pictures(tmp_path):
    """tick(defer_images=True, urgent=...) with a render worker: the frame comes back at once, its
    pictures in two tickets (the urgent vehicles' first); fetched, they are the in-process loop's."""
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path)
    record = RecordConfig(cameras=("left", "dash"), image_size=32)
    seen: dict[str, list] = {"worker": [], "local": []}
    for kind in seen:
        with SumoSession(SessionConfig(sumocfg=str(cfg), seed=0)) as s, \
                open_bridge(cfg.with_name("t.net.xml"), record, worker=kind == "worker") as bridge:
            loop = FrameLoop(s.sim, record=record, step_length_s=0.05, bridge=bridge)
            for _ in range(160):
                s.step()
                for vid in s.sim.simulation.getDepartedIDList():
                    loop.spawn(vid, sensor_seed=1)
                tracked = sorted(loop.tracked)
                tick = loop.tick(defer_images=True, urgent=tracked[:1])
                if tick is None or tick.frame is None or len(tick.vehicles) < 2:
                    continue
                if kind == "worker":
                    (t0, first, u0), (t1, rest, u1) = tick.pending
                    assert (first, u0, u1) == ((tracked[0],), True, False) and set(rest) == set(tracked[1:])
                    assert all(tick.vehicles[v].images is None for v in tracked)
                    drawn = {**loop.collect(t0), **loop.collect(t1)}
                else:
                    assert tick.pending == ()  # drawn in place: nothing to fetch
                    drawn = {v: f.images for v, f in tick.vehicles.items()}
                seen[kind].append({v: drawn[v] for v in tracked})
    assert len(seen["worker"]) == len(seen["local"]) > 20
    for a, b in zip(seen["worker"], seen["local"], strict=True):
        assert a.keys() == b.keys()
        assert all(np.array_equal(a[v][c], b[v][c]) for v in a for c in ("left", "dash"))
