"""Events selection over factory traffic: a SUMO-only pre-pass finds collisions and near misses, only
their last seconds (plus some calm driving) are rendered, and the recording run replays the pre-pass."""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.data.dataset import check_dataset, read_dataset_json, read_manifest, write_manifest
from risk_plugin.data.factory import FactoryConfig, build_factory
from risk_plugin.data.record_traffic import Fate, TrafficConfig, TrafficRun, plan_runs
from risk_plugin.errors import UserError
from risk_plugin.sim.frames import RecordConfig
from tests.helpers import run_cli

TINY = RecordConfig(image_size=16)
# one junction with many careless drivers and dense demand: several collisions within 20 s (found by experiment)
NET = FactoryConfig(nets=1, seed=5, kinds=("junction",), insert_until_s=10, careless_share=0.8, period_s=(0.5, 0.8))
BEFORE_S, MARGIN_S, NEAR_M = 2.0, 1.0, 1.0


@dataclass
class Recorded:
    traffic: TrafficConfig
    run: TrafficRun
    fates: dict[str, Fate]
    chosen: dict[str, tuple[str, tuple[float, float]]]
    episodes: list
    trips: int


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    import xml.etree.ElementTree as ET

    built = build_factory(tmp_path_factory.mktemp("events") / "nets", NET)
    sumocfg = str(built.sumocfgs()[0])
    traffic = TrafficConfig(sumocfg=sumocfg, select="events", end_s=22.0, before_s=BEFORE_S, margin_s=MARGIN_S,
                            near_miss_m=NEAR_M, calm_probability=0.3)
    spec = plan_runs(traffic, seed=0)[0]
    first = TrafficRun(traffic, TINY, spec)
    fates = first.prepass()
    chosen = first.select(fates)
    run = TrafficRun(traffic, TINY, spec)  # a fresh run: its own pre-pass, then the recording pass
    episodes = list(run)
    trips = len(ET.parse(Path(sumocfg).parent / "trips.rou.xml").getroot().findall("trip"))
    return Recorded(traffic, run, fates, chosen, episodes, trips)


def _window(f: Fate, t_event: float) -> tuple[float, float]:
    return (max(f.depart_s, t_event - BEFORE_S), t_event + MARGIN_S)


# -- the pre-pass and the selection --------------------------------------------------------------
def test_prepass_finds_collisions_and_select_keeps_their_last_seconds(recorded):
    fates, chosen, traffic = recorded.fates, recorded.chosen, recorded.traffic
    assert len(fates) == recorded.trips  # every trip departed and was followed
    for f in fates.values():
        assert 0 < f.depart_s <= f.leave_s <= traffic.end_s + 1e-9
        assert f.closest_t is None or f.depart_s <= f.closest_t <= f.leave_s
        if f.hit_t is not None:
            assert f.depart_s <= f.hit_t <= f.leave_s
            assert f.closest_m < NEAR_M  # contact: the boxes touch (or SUMO saw them meet)
    hits = {v: f for v, f in fates.items() if f.hit_t is not None}
    near = {v: f for v, f in fates.items() if f.hit_t is None and f.closest_m < NEAR_M}
    assert len(hits) >= 2  # careless drivers do collide here (a collision involves two vehicles)
    # every collision and near miss is kept, with the seconds before it
    assert {v for v, (k, _) in chosen.items() if k == "collision"} == set(hits)
    assert {v for v, (k, _) in chosen.items() if k == "near_miss"} == set(near)
    for vid, f in hits.items():
        assert chosen[vid][1] == pytest.approx(_window(f, f.hit_t), abs=1e-9)
    for vid, f in near.items():
        assert f.closest_m < NEAR_M and f.hit_t is None and f.closest_m > 0
        assert chosen[vid][1] == pytest.approx(_window(f, f.closest_t), abs=1e-9)
    calm = {v: w for v, (k, w) in chosen.items() if k == "calm"}
    assert calm  # 30 % of the others
    for vid, (t0, t1) in calm.items():
        f = fates[vid]
        assert f.hit_t is None and f.closest_m >= NEAR_M
        assert t1 - t0 == pytest.approx(BEFORE_S + MARGIN_S, abs=1e-9)
        assert f.depart_s - 1e-9 <= t0 and t1 <= f.leave_s + 1e-9
    others = [v for v in fates if v not in chosen]
    assert others  # a sample of the calm vehicles, not everybody
    s = recorded.run.stats
    assert (s.collisions, s.near_misses, s.calm) == (len(hits), len(near), len(calm))

    # calm_probability 0: no calm, the same events; a bigger near-miss distance: more near misses
    spec = recorded.run.spec
    no_calm = TrafficRun(replace(traffic, calm_probability=0.0), TINY, spec).select(fates)
    assert {v: c for v, c in chosen.items() if c[0] != "calm"} == no_calm
    narrow = TrafficRun(replace(traffic, near_miss_m=0.005, calm_probability=0.0), TINY, spec).select(fates)
    assert {v for v, (k, _) in narrow.items() if k == "near_miss"} == \
        {v for v, f in fates.items() if f.hit_t is None and f.closest_m < 0.005}
    assert {v for v, (k, _) in narrow.items() if k == "collision"} == set(hits)
    wide_run = TrafficRun(replace(traffic, near_miss_m=2.0, calm_probability=0.0), TINY, spec)
    wide_fates = wide_run.prepass()  # the pre-pass looks for approaches under near_miss_m
    assert {v: f.hit_t for v, f in wide_fates.items()} == {v: f.hit_t for v, f in fates.items()}  # same traffic
    for vid, f in fates.items():
        if f.closest_m < NEAR_M:
            assert (wide_fates[vid].closest_m, wide_fates[vid].closest_t) == (f.closest_m, f.closest_t)
    wide = wide_run.select(wide_fates)
    wide_near = {v for v, (k, _) in wide.items() if k == "near_miss"}
    assert wide_near == {v for v, f in wide_fates.items() if f.hit_t is None and f.closest_m < 2.0}
    assert wide_near > set(near)  # vehicles passing 1-2 m apart are near misses now
    assert all(NEAR_M <= wide_fates[v].closest_m < 2.0 for v in wide_near - set(near))
    # at most max_episodes, earliest events first
    two = TrafficRun(replace(traffic, max_episodes=2), TINY, spec).select(fates)
    events = sorted([(f.hit_t, v) for v, f in hits.items()] + [(f.closest_t, v) for v, f in near.items()])
    assert list(two) == [v for _, v in events[:2]]


# -- the recording pass replays the pre-pass -----------------------------------------------------
def test_recorded_episodes_are_the_selected_windows(recorded):
    fates, chosen, run = recorded.fates, recorded.chosen, recorded.run
    episodes = recorded.episodes
    assert run.stats.dropped_unfinished == 0 and run.stats.episodes == len(episodes)
    by_vehicle = {e.meta["parameters"]["vehicle_id"]: e for e in episodes}
    assert len(by_vehicle) == len(episodes)
    # the recording's own pre-pass chose the same vehicles and seconds: SUMO is deterministic for a seed
    assert {v: e.meta["parameters"]["kind"] for v, e in by_vehicle.items()} == {v: k for v, (k, _) in chosen.items()}
    assert run.stats.vehicles == len(fates)
    for vid, ep in by_vehicle.items():
        kind, (t0, t1) = chosen[vid]
        t = ep.time_s
        assert t[0] >= t0 - 1e-6 and t[-1] <= t1 + 1e-6
        assert t[0] <= t0 + 0.05 + 1e-6 and t[-1] >= t1 - 0.05 - 1e-6  # the whole window, no more
        np.testing.assert_allclose(np.diff(t), 0.05, atol=1e-6)
        np.testing.assert_allclose(t / 0.05, np.round(t / 0.05), atol=1e-6)  # on the 20 Hz grid
        n = len(t)
        assert ep.state.shape[0] == ep.action.shape[0] == ep.time_to_event_s.shape[0] == n
        assert set(ep.images) == set(TINY.cameras)
        for cam, img in ep.images.items():
            assert img.shape == (n, 16, 16, 3) and img.dtype == np.uint8
            assert (img.reshape(n, -1).max(axis=1) > 0).all(), cam  # rendered, every frame
        np.testing.assert_allclose(ep.time_to_event_s, ep.event_time_s - t, atol=1e-5)
        assert ep.episode_id.startswith(f"{run.spec.task_id}-") and ep.meta["parameters"]["depart_s"] == \
            pytest.approx(fates[vid].depart_s)
        f = fates[vid]
        if kind == "collision":
            assert ep.collided and ep.meta["parameters"]["collided_with"] in fates
            assert ep.event_time_s == pytest.approx(f.hit_t, abs=1e-9)  # pass 2 saw the pre-pass's collision
            p = ep.meta["parameters"]
            assert min(x for x in (p["sumo_collision_time_s"], p["geometric_collision_time_s"]) if x is not None) \
                == pytest.approx(f.hit_t, abs=1e-9)
            assert np.abs(ep.time_to_event_s).min() <= 0.05 + 1e-6
            assert ep.time_to_event_s[-1] == pytest.approx(-MARGIN_S, abs=1e-5)
            assert ep.time_to_event_s[0] == pytest.approx(min(BEFORE_S, f.hit_t - f.depart_s), abs=0.05 + 1e-5)
        elif kind == "near_miss":
            assert not ep.collided and ep.event_time_s == pytest.approx(f.closest_t, abs=1e-9)
            assert ep.meta["min_distance_m"] == pytest.approx(f.closest_m, abs=1e-9)
        else:
            assert not ep.collided and ep.event_time_s == pytest.approx(t1 - MARGIN_S, abs=1e-9)
            assert ep.meta["min_distance_m"] >= NEAR_M
    collided = [e for e in episodes if e.collided]
    assert len(collided) == sum(k == "collision" for k, _ in chosen.values()) >= 2
    partners = {e.meta["parameters"]["collided_with"] for e in collided}
    assert partners <= set(by_vehicle)  # both vehicles of each collision are recorded


# -- generate over the factory, resume ------------------------------------------------------------
def test_generate_factory_dataset_and_resume(tmp_path):
    # recorded with every sensor (radar and road): reading them must not change the traffic, or the
    # recording run would not repeat the pre-pass's collisions
    from risk_plugin.data.dataset import dataset_stats
    from risk_plugin.data.generate import GenerateConfig, generate
    from risk_plugin.sim.radar import RadarConfig

    cfg = GenerateConfig(
        episodes=2, seed=0, record=replace(TINY, radar=RadarConfig(), road=True),
        factory=replace(NET, nets=2),
        traffic=TrafficConfig(sumocfg="", select="events", end_s=20.0, before_s=BEFORE_S, calm_probability=0.3))
    out = tmp_path / "data"
    quiet = lambda _msg: None  # noqa: E731
    summary = generate(cfg, out=out, workers=1, progress=False, log=quiet)
    nets = json.loads((out / "nets" / "factory.json").read_text())
    assert nets["built"] == ["junction-0000", "junction-0001"] and nets["rejected"] == {}
    rows = read_manifest(out)
    assert summary["episodes"] == summary["new_episodes"] == len(rows)
    by_scenario: dict[str, list] = {}
    for r in rows:
        by_scenario.setdefault(r["scenario"], []).append(r)
    assert [r["episode_id"] for r in by_scenario.pop("from_right")] == ["from_right-000000"]
    assert [r["episode_id"] for r in by_scenario.pop("from_left")] == ["from_left-000001"]
    assert set(by_scenario) == {"junction-0000", "junction-0001"}  # both nets gave episodes
    for net_id, net_rows in by_scenario.items():
        for r in net_rows:
            p = json.loads(r["parameters"])
            assert r["source"] == "sumocfg" and r["episode_id"].startswith(f"{net_id}-r000-")
            assert p["kind"] in ("collision", "near_miss", "calm") and p["run_episodes"] == len(net_rows)
            assert r["collided"] == (p["kind"] == "collision")
            assert p["sumocfg"] == "scenario.sumocfg" and r["delay_s"] is None
            assert r["n_frames"] <= (BEFORE_S + 1.0) / 0.05 + 1  # only the window, not the whole drive
    assert any(r["collided"] for rs in by_scenario.values() for r in rs)
    assert dataset_stats(out)["replay_mismatches"] == 0
    info = read_dataset_json(out)
    assert info["source"] == "factory" and info["factory"]["nets"] == nets["built"]
    assert info["config"]["factory"]["nets"] == 2 and info["config"]["traffic"]["select"] == "events"
    assert check_dataset(out).ok
    rc, stdout, err = run_cli(["dataset", "check", str(out)])
    assert rc == 0, stdout + err
    assert f"{len(rows)} of {len(rows)} episodes ok, 0 bad" in stdout

    # resume with nothing left to do: every episode kept, nothing rewritten
    files = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").iterdir()}
    again = generate(cfg, out=out, workers=1, progress=False, resume=True, log=quiet)
    assert again["new_episodes"] == 0 and again["kept_episodes"] == len(rows)
    assert read_manifest(out) == rows
    assert {p.name: p.stat().st_mtime_ns for p in (out / "episodes").iterdir()} == files
    # as if killed: one scenario episode and net 1's run missing from the manifest; resume redoes them
    # and gives the uninterrupted run's manifest (every column, sha256 included)
    write_manifest(out, [r for r in rows if r["scenario"] not in ("from_left", "junction-0001")])
    resumed = generate(cfg, out=out, workers=1, progress=False, resume=True, log=quiet)
    assert resumed["new_episodes"] == 1 + len(by_scenario["junction-0001"])
    assert read_manifest(out) == rows and check_dataset(out).ok

    # a dataset of one net, resumed with two: it grows to the two-net dataset (the plan's first net is
    # the same net with the same runs), running only the new net's run
    small = tmp_path / "one-net"
    generate(replace(cfg, factory=replace(NET, nets=1)), out=small, workers=1, progress=False, log=quiet)
    said: list[str] = []
    grown = generate(cfg, out=small, workers=1, progress=False, resume=True, log=said.append)
    assert grown["new_episodes"] == len(by_scenario["junction-0001"])
    assert read_manifest(small) == rows and check_dataset(small).ok
    assert read_dataset_json(small)["config"] == info["config"]
    assert any("extending" in m and "from 1 to 2 nets" in m for m in said)
    # fewer nets is another config: refused before anything changes
    before = (small / "dataset.json").read_bytes(), (small / "nets" / "factory.json").read_bytes()
    with pytest.raises(UserError, match="different config .*differs in factory"):
        generate(replace(cfg, factory=replace(NET, nets=1)), out=small, workers=1, progress=False, resume=True,
                 log=quiet)
    assert ((small / "dataset.json").read_bytes(), (small / "nets" / "factory.json").read_bytes()) == before


def test_an_event_near_the_end_of_the_run_is_kept(tmp_path):
    """A collision just before end_s: its window is cut at end_s and the episode kept, never dropped."""
    from risk_plugin.data.factory import FactoryConfig, build_factory
    from risk_plugin.data.record_traffic import TrafficConfig, TrafficRun, plan_runs
    from risk_plugin.sim.frames import RecordConfig

    built = build_factory(tmp_path / "nets", FactoryConfig(nets=1, seed=5, kinds=("junction",), insert_until_s=10,
                                                           careless_share=0.8, period_s=(0.5, 0.8)))
    cfg = TrafficConfig(sumocfg=str(built.sumocfgs()[0]), select="events", end_s=20.0, before_s=2.0,
                        calm_probability=0.0)
    spec = plan_runs(cfg, seed=0)[0]
    run = TrafficRun(cfg, RecordConfig(image_size=16), spec)
    selected = run.select(run.prepass())
    assert all(t1 <= cfg.end_s + 1e-9 for _, (_, t1) in selected.values())
    late = [v for v, (k, (_, t1)) in selected.items() if k == "collision" and t1 >= cfg.end_s - 1e-9]
    episodes = list(TrafficRun(cfg, RecordConfig(image_size=16), spec))
    assert run.stats.collisions == sum(e.meta["parameters"]["kind"] == "collision" for e in episodes)
    assert {e.meta["parameters"]["vehicle_id"] for e in episodes} == set(selected)
    assert late, "this net's seed is chosen for a collision within margin_s of end_s"
