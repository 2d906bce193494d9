"""run's progress bar (simulated time against --end, RTF, equipped and flagged vehicles) and its
torch threads (one by default, for the run only)."""
from __future__ import annotations

import pytest
import torch

from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.run import RunConfig, run
from risk_plugin.sim.equip import EquipPolicy
from tests.helpers import COLLIDING_FLOWS, build_tiny_net, one_line_error, run_cli


def test_progress_bar_and_threads(tmp_path, tiny_model_dir, capfd):
    sumocfg = build_tiny_net(tmp_path / "net", flows=COLLIDING_FLOWS)
    seen: list[int] = []
    before = torch.get_num_threads()
    cfg = RunConfig(sumocfg=str(sumocfg), model=str(tiny_model_dir), end_s=5.0, torch_threads=1,
                    plugin=PluginConfig(samples=2, flag_threshold=0.0, color_by_risk=False),
                    equip=EquipPolicy(probability=1.0, seed=0))
    res = run(cfg, progress=True, on_frame=lambda *a: seen.append(torch.get_num_threads()))
    assert set(res.collisions) == {"m", "p"}
    assert seen and set(seen) == {1}  # one thread while the model runs ...
    assert torch.get_num_threads() == before  # ... and the caller's threads back afterwards
    err = capfd.readouterr().err
    last = err.split("\r")[-1].strip()  # the bar as a terminal shows it at the end
    # 5 simulated seconds of 5, every vehicle equipped (3) and flagged (threshold 0)
    assert last.startswith("run: 5/5 sim s |") and "RTF " in last and "3 equipped, 3 flagged" in last, err
    # without progress nothing is drawn
    run(cfg)
    assert capfd.readouterr().err == ""


def test_threads_must_be_a_positive_integer(tmp_path):
    with pytest.raises(FieldError, match="torch_threads must be an integer >= 1"):
        RunConfig(scenario="from_right", torch_threads=0)
    rc, _, err = run_cli(["run", "--scenario", "from_right", "--threads", "0"])
    assert "--threads must be an integer >= 1" in one_line_error(rc, err)
