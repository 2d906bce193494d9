"""`bench step` serves the shipped model as `run` does: with the inputs its model.json names."""
from __future__ import annotations

from importlib import resources
from pathlib import Path


def test_a_timed_step_serves_the_shipped_model_its_radar() -> None:
    from risk_plugin.bench.step import _timed
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.sim.frames import RecordConfig, open_bridge

    model, meta = load(resolve_model_dir(None))
    assert meta.get("radar")  # the shipped traffic model reads a radar: the served row must carry it
    net = Path(str(resources.files("sumo_nets") / "intersection.net.xml"))
    with open_bridge(net, RecordConfig(cameras=tuple(model.config.cameras),
                                       image_size=int(model.config.image_size))) as bridge:
        out = _timed(model, bridge, equipped=2, samples=4, sim_s=0.6, seed=0, model_meta=meta)
    assert abs(out["sim_s"] - 0.6) < 1e-9 and out["wall_s"] > 0 and out["mean_equipped"] > 0
