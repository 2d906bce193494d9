"""risk-plugin contacts: a real run's contact replayed from SUMO to the step it was seen, drawn,
and the table by kind; an evaluation without contacts or nets is refused in one line."""
from __future__ import annotations

import json
import shutil

import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.contact_sheets import contact_sheets, pick, read_eval_contacts
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.run import RunConfig, run
from risk_plugin.sim.equip import EquipPolicy
from tests.helpers import COLLIDING_FLOWS, build_tiny_net, one_line_error, run_cli

PNG = b"\x89PNG\r\n\x1a\n"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def eval_dir(tmp_path, tiny_model_dir):
    """A traffic-eval directory's layout (config.json, nets/<net>/, runs/<net>.json) around one real
    5 s run of the tiny T-junction where the careless m hits p at t = 4.3 s."""
    net_dir = tmp_path / "eval" / "nets" / "tee"
    sumocfg = build_tiny_net(tmp_path / "src", flows=COLLIDING_FLOWS)
    net_dir.mkdir(parents=True)
    for f in sumocfg.parent.iterdir():
        shutil.copy(f, net_dir / f.name)
    shutil.copy(net_dir / "t.net.xml", net_dir / "net.net.xml")
    shutil.copy(net_dir / "t.sumocfg", net_dir / "scenario.sumocfg")
    res = run(RunConfig(sumocfg=str(net_dir / "scenario.sumocfg"), model=str(tiny_model_dir), end_s=5.0, seed=3,
                        plugin=PluginConfig(samples=2, color_by_risk=False, seed=3),
                        equip=EquipPolicy(probability=1.0, seed=3)))
    assert set(res.collisions) == {"m", "p"}
    runs = tmp_path / "eval" / "runs"
    runs.mkdir()
    (runs / "tee.json").write_text(json.dumps(res.summary()))
    (tmp_path / "eval" / "config.json").write_text(json.dumps({"seed": 3}))
    return tmp_path / "eval"


def test_a_real_contact_is_replayed_drawn_and_tabled(tmp_path, eval_dir):
    contacts, seeds = read_eval_contacts([eval_dir])
    assert seeds == {eval_dir: 3}
    # each of the two vehicles' first contact: the same crossing, from either side
    assert sorted(c.contact["vehicle_id"] for c in contacts) == ["m", "p"]
    for c in contacts:
        assert c.net == "tee" and c.contact["kind"] == "crossing" and c.contact["counts"]
        assert c.contact["time_s"] == pytest.approx(4.3, abs=0.2)
    res = contact_sheets([eval_dir], out=tmp_path / "sheets", per_kind=4, seed=0)
    # one contact seen first by both: drawn once; the replay found both vehicles at the step of the
    # contact (SUMO is deterministic)
    assert (res["contacts"], res["drawn"], res["replay_mismatches"]) == (2, 1, 0)
    assert res["sheets"] == [str(tmp_path / "sheets" / "contacts_crossing.png")]
    assert (tmp_path / "sheets" / "contacts_crossing.png").read_bytes()[:8] == PNG
    (row,) = res["kinds"]
    assert (row["kind"], row["contacts"], row["counted"]) == ("crossing", 2, 2)
    assert row["class_pairs"] == {"passenger–passenger": 2}
    md = (tmp_path / "sheets" / "contacts.md").read_text()
    assert md.startswith("# Contacts of eval\n") and "| crossing | 2 |" in md
    assert "![contacts_crossing](contacts_crossing.png)" in md
    assert str(tmp_path) not in md  # the sheet names no path of this machine


def test_pick_is_seeded_and_capped(eval_dir):
    contacts, _ = read_eval_contacts([eval_dir])
    one = pick(contacts, per_kind=1, seed=5)
    assert list(one) == ["crossing"] and len(one["crossing"]) == 1
    assert pick(contacts, per_kind=1, seed=5) == one
    # m's and p's first contacts are one contact: whatever the seed, it is drawn once, from the side listed first
    first = contacts[0].contact["vehicle_id"]
    assert all([c.contact["vehicle_id"] for c in pick(contacts, per_kind=4, seed=s)["crossing"]] == [first]
               for s in range(6))


def test_bad_input_is_one_line(tmp_path, eval_dir):
    with pytest.raises(UserError, match="is not a traffic-eval directory"):
        read_eval_contacts([tmp_path / "nowhere"])
    summary = json.loads((eval_dir / "runs" / "tee.json").read_text())
    del summary["contacts"]
    (eval_dir / "runs" / "tee.json").write_text(json.dumps(summary))
    rc, _, err = run_cli(["contacts", str(eval_dir), "--out", str(tmp_path / "sheets")])
    assert rc == 2 and "records no contacts" in one_line_error(rc, err)
    rc, _, err = run_cli(["contacts", str(eval_dir), "--out", str(tmp_path / "sheets"), "--per-kind", "0"])
    assert rc == 2 and "--per-kind must be >= 1" in one_line_error(rc, err)
    assert not (tmp_path / "sheets" / "contacts.md").exists()
