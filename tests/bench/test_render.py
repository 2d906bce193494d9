"""Smoke test of the render benchmark and the memory soak (timings are never asserted)."""
from __future__ import annotations

import json

from risk_plugin.bench.render import SyntheticTraffic, bench_render, default_net_path, soak


def test_bench_render_figures() -> None:
    rows = bench_render(repeats=1, iters=1, sizes=(32, 64))
    json.dumps(rows)
    figures = ("frames_per_s", "frames_per_s_no_cull", "cull_speedup", "overhead_ratio")
    assert [(r["figure"], r["image_size"], r["vehicles"]) for r in rows] == [
        (fig, size, n) for size in (32, 64) for n in (2, 30) for fig in figures
    ]
    for r in rows:
        assert r["bench"] == "render" and r["cameras"] == 3 and r["value"] > 0
        assert r["unit"] == ("frames/s" if r["figure"].startswith("frames_per_s") else "ratio")


def test_soak_bodies_bounded() -> None:
    out = soak(300, render_every=50)
    assert out["vehicle_ids_seen"] > 30  # traffic really churned
    assert out["bodies_end"] == out["bodies_max"] <= 4 + 1 + 4 * 30
    assert out["renders"] == 6 and out["rss_end_mb"] > 0


def test_synthetic_traffic_churns_ids() -> None:
    traffic = SyntheticTraffic(default_net_path(), 10, seed=0)
    first = {s.vehicle_id for s in traffic.states()}
    for _ in range(400):
        states = traffic.step(0.05)
    assert len(states) == 10 and states[0].vehicle_id == "ego"
    assert {s.vehicle_id for s in states} != first
