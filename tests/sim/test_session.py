"""The SUMO adapter: start/stop on every path, bad inputs as one-line user errors."""
from __future__ import annotations

import pytest

from risk_plugin.errors import UserError
from risk_plugin.sim.scenarios import default_net_file
from risk_plugin.sim.session import SessionConfig, SumoSession


def _libsumo_loaded() -> bool:
    import libsumo

    return bool(libsumo.isLoaded())


def test_snapshot_reports_pose_and_dimensions():
    with SumoSession(SessionConfig(net_file=str(default_net_file()), seed=1)) as s:
        assert s.step_length_s == pytest.approx(0.05)
        s.sim.route.add("r", ["W2C", "C2E"])
        s.sim.vehicle.add("v", "r", depart="now", departPos="50", departSpeed="0")
        s.step()
        (v,) = s.snapshot()
        assert v.vehicle_id == "v"
        assert (v.x_front_m, v.y_front_m) == pytest.approx((50.0, 148.25))
        assert v.angle_deg == pytest.approx(90.0)  # heading east
        assert v.length_m == 5.0 and v.width_m == 1.8  # SUMO's default passenger car
        assert v.centre_xy == pytest.approx((47.5, 148.25))
    assert not _libsumo_loaded()


def test_session_closes_when_the_body_raises():
    with pytest.raises(RuntimeError), SumoSession(SessionConfig(net_file=str(default_net_file()))):
        raise RuntimeError("boom")
    assert not _libsumo_loaded()


def test_missing_malformed_and_refused_nets(tmp_path):
    with pytest.raises(UserError, match="not found"):
        SumoSession(SessionConfig(net_file=str(tmp_path / "none.net.xml"))).start()
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='a'")
    with pytest.raises(UserError, match="malformed"):
        SumoSession(SessionConfig(net_file=str(bad))).start()
    wrong = tmp_path / "wrong.net.xml"
    wrong.write_text("<routes/>")
    with pytest.raises(UserError, match="not a SUMO net"):
        SumoSession(SessionConfig(net_file=str(wrong))).start()
    refused = tmp_path / "refused.net.xml"
    refused.write_text('<net version="1.20"><edge id="e" from="nowhere" to="nothing"><lane id="e_0" index="0" '
                       'speed="10" length="10" shape="0,0 10,0"/></edge></net>')
    # SUMO segfaults on such a net, so it is refused before SUMO sees it
    with pytest.raises(UserError, match="missing junction 'nowhere'"):
        SumoSession(SessionConfig(net_file=str(refused))).start()
    assert not _libsumo_loaded()


@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_sumo_refusal_carries_sumos_own_reason(tmp_path, backend):
    cfg = tmp_path / "bad.sumocfg"
    cfg.write_text(f'<configuration><input><net-file value="{tmp_path / "gone.net.xml"}"/></input></configuration>')
    with pytest.raises(UserError, match=r"SUMO refused to start .*gone\.net\.xml.* is not accessible"):
        SumoSession(SessionConfig(sumocfg=str(cfg), backend=backend)).start()
    assert not _libsumo_loaded()


def test_config_rejects_impossible_settings():
    with pytest.raises(UserError):
        SessionConfig(net_file="x.net.xml", backend="carla")
    with pytest.raises(UserError):
        SessionConfig(net_file="x.net.xml", gui=True)
    with pytest.raises(UserError):
        SessionConfig()
    with pytest.raises(UserError):
        SessionConfig(net_file="x.net.xml", step_length_s=0.0)


def test_a_sumocfg_with_sumo_gui_options_runs_headless_with_one_warning(tmp_path, capfd):
    """Published scenarios carry options only sumo-gui knows (osg-view): headless, they are dropped
    with one warning naming them, from a copy whose files still resolve against the scenario's
    folder (an output named relatively lands there); the user's file is untouched."""
    import shutil
    import xml.etree.ElementTree as ET

    from risk_plugin.sim.session import headless_sumocfg
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path / "scenario")
    shutil.move(cfg.parent / "t.rou.xml", cfg.parent / "routes.rou.xml")
    cfg.write_text('<configuration><input><net-file value="t.net.xml"/><route-files value="routes.rou.xml"/></input>'
                   '<output><summary-output value="out/summary.xml"/></output>'
                   '<gui_only><osg-view value="true"/><gui-settings-file value="view.xml"/></gui_only></configuration>')
    (cfg.parent / "out").mkdir()
    before = cfg.read_bytes()
    (tmp_path / "tmp").mkdir()
    copy, dropped = headless_sumocfg(cfg, tmp_path / "tmp")
    assert dropped == ["gui-settings-file", "osg-view"] and copy != cfg.resolve()
    root = ET.parse(copy).getroot()
    assert root.find("input/net-file").get("value") == str((cfg.parent / "t.net.xml").resolve())
    assert root.find("output/summary-output").get("value") == str((cfg.parent / "out" / "summary.xml").resolve())
    assert root.find("gui_only/osg-view") is None
    # a sumocfg plain sumo runs as it is stays itself
    plain = build_tiny_net(tmp_path / "plain")
    assert headless_sumocfg(plain, tmp_path / "tmp") == (plain.resolve(), [])

    capfd.readouterr()
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=0)) as s:
        for _ in range(40):
            s.step()
        assert s.sim.vehicle.getIDCount() > 0  # the routes were found through the copy
        tmp_copy = s._headless_dir.name
    err = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
    assert err == [f"risk-plugin: warning: {cfg}: dropped sumo-gui's own option(s), which a headless run does not "
                   f"use or know: gui-settings-file, osg-view"]
    assert (cfg.parent / "out" / "summary.xml").is_file()  # the output where the scenario's folder says
    assert cfg.read_bytes() == before
    from pathlib import Path

    assert not Path(tmp_copy).exists()  # the copy goes with the session
