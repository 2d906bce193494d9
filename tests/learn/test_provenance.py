"""A model's ``data_command`` recreates its corpus: parsed back by ``generate``'s own parser it asks
for the same ``GenerateConfig`` that the corpus's dataset.json holds."""
from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from risk_plugin.cli.data import config_from_args
from risk_plugin.cli.main import build_parser
from risk_plugin.config import to_dict
from risk_plugin.learn.provenance import data_command

REPO_SUMOCFG = str(Path(__file__).resolve().parents[2] / "sumo_nets" / "intersection_traffic.sumocfg")


def _config(argv: list[str]) -> dict:
    return to_dict(config_from_args(build_parser().parse_args(argv)))


@pytest.mark.parametrize("flags", [
    # RECIPE=mixed's corpus: two careless styles, every road user, labelled by the truth rule
    ["--episodes", "160", "--image-size", "32", "--radar", "--road", "--conflict", "--factory-nets", "48",
     "--factory-seed", "40", "--junction-types", "priority,traffic_light,right_before_left", "--insert-until", "240",
     "--factory-careless-share", "0.3", "--careless-style", "ignore_foes,tailgate",
     "--vehicle-mix", "bus:0.03,truck:0.05,motorcycle:0.04,bicycle:0.06", "--before", "6",
     "--calm-probability", "0.25", "--label-truth", "rule"],
    # one style (the default), SUMO's list as the truth
    ["--factory-nets", "4", "--factory-seed", "3", "--label-truth", "sumo", "--careless-style", "tailgate"],
    ["--factory-nets", "2", "--label-truth", "any"],
    # a user's sumocfg, every equipped vehicle, the default truth
    ["--sumocfg", REPO_SUMOCFG, "--equip-probability", "0.5", "--careless-share", "0.2", "--end", "90"],
    # the paper's scenarios only
    ["--episodes", "12", "--scenarios", "from_left,headon_miss"],
])
def test_the_data_command_asks_for_the_corpus_it_came_from(flags):
    argv = ["generate", "--out", "DATA", "--seed", "0", *flags]
    recorded = _config(argv)
    command = data_command("DATA", {"config": recorded})
    words = shlex.split(command)
    assert words[:2] == ["risk-plugin", "generate"]
    assert _config(words[1:]) == recorded, command


def test_a_corpus_recorded_before_the_truth_rule_was_labelled_by_every_contact():
    recorded = _config(["generate", "--out", "DATA", "--seed", "0", "--factory-nets", "2"])
    del recorded["traffic"]["label_truth"]  # dataset.json of a corpus recorded before the rule
    assert shlex.split(data_command("DATA", {"config": recorded}))[-2:] == ["--label-truth", "any"]


@pytest.mark.parametrize(("flags", "vclasses"), [
    (["--factory-nets", "2", "--vehicle-mix", "bus:0.03,bicycle:0.06"], ["passenger", "bus", "bicycle"]),
    (["--factory-nets", "2"], ["passenger"]),
    (["--episodes", "12", "--scenarios", "from_left,headon_miss"], ["passenger"]),
    # a user's traffic: its egos may be any class, and dataset.json does not say which
    (["--sumocfg", REPO_SUMOCFG, "--equip-probability", "0.5"], None),
])
def test_the_classes_a_corpus_trains_are_read_from_its_dataset_json(flags, vclasses):
    from risk_plugin.learn.provenance import dataset_vclasses

    assert dataset_vclasses({"config": _config(["generate", "--out", "DATA", "--seed", "0", *flags])}) == vclasses
