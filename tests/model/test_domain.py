"""The driving domain (risk_plugin/model/domain.py): scores worked out by hand, the block, the domain
of a set of vehicles, and the served ood with it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.model.domain import UNSEEN, DrivingDomain, domain_of


def _domain(**kw):
    base = dict(junction_types=("priority", "traffic_light"), vclasses=("passenger",),
                ranges={"tau": (0.4, 1.0), "minGap": (2.5, 2.5), "jmIgnoreFoeProb": (0.0, 0.0)})
    return DrivingDomain(**{**base, **kw})


def test_a_vehicle_scores_its_distance_outside_each_range_in_tenths_of_its_magnitude():
    d = _domain()
    assert d.score_vehicle("passenger", {"tau": 0.7, "minGap": 2.5, "jmIgnoreFoeProb": 0.0}) == 0.0
    # tau 0.25: 0.15 below 0.4, in units of 0.1 * max(|0.4|, |1.0|) = 0.1 -> 1.5
    assert d.score_vehicle("passenger", {"tau": 0.25}) == pytest.approx(1.5)
    # minGap 0.5: 2.0 below 2.5, in units of 0.25 -> 8; the largest parameter decides
    assert d.score_vehicle("passenger", {"tau": 0.25, "minGap": 0.5}) == pytest.approx(8.0)
    # a range fitted at 0 alone has the floor 0.1 as its magnitude: 0.05 over -> 0.05 / 0.01 = 5
    assert d.score_vehicle("passenger", {"jmIgnoreFoeProb": 0.05}) == pytest.approx(5.0)
    # a tenth outside is exactly 1 (tau 1.1 over [0.4, 1.0])
    assert d.score_vehicle("passenger", {"tau": 1.1}) == pytest.approx(1.0)
    # NaN (a parameter its model lacks) and parameters the domain has no range of are not compared
    assert d.score_vehicle("passenger", {"tau": math.nan, "lcAssertive": 9.0}) == 0.0
    assert d.score_vehicle("bicycle", {"tau": 0.7}) == UNSEEN
    assert d.score_vehicle("bicycle", {"minGap": 0.5}) == pytest.approx(8.0)  # the larger of the two


def test_a_junction_type_the_fit_never_saw_is_unseen():
    d = _domain()
    assert d.score_junction("priority") == 0.0 and d.score_junction(None) == 0.0
    assert d.score_junction("allway_stop") == UNSEEN


def test_the_domain_of_vehicles_spans_their_ranges_and_classes():
    d = domain_of([("passenger", {"tau": 1.0, "minGap": 2.5}), ("passenger", {"tau": 0.4, "minGap": math.nan}),
                   ("bus", {"tau": 0.8, "minGap": 3.0})], ["priority", "dead_end", "priority"])
    assert d.ranges == {"tau": (0.4, 1.0), "minGap": (2.5, 3.0)}
    assert d.vclasses == ("bus", "passenger") and d.junction_types == ("dead_end", "priority")
    with pytest.raises(UserError, match="no vehicles"):
        domain_of([], ["priority"])


def test_the_block_round_trips_and_bad_blocks_are_one_line_errors():
    d = _domain()
    assert DrivingDomain.from_block(d.to_block()) == d
    bad = [("not a dict", "must be an object"), ({**d.to_block(), "radius": 5}, "radius is not a field"),
           ({**d.to_block(), "vclasses": "passenger"}, "vclasses must be a list"),
           ({**d.to_block(), "ranges": {"tau": [1.0, 0.4]}}, "lo <= hi"),
           ({**d.to_block(), "ranges": {"speed": [1, 2]}}, "not a parameter"),
           ({**d.to_block(), "ranges": {"tau": [1.0]}}, r"\[lo, hi\]"),
           ({**d.to_block(), "tolerance": 0}, "tolerance must be > 0"),
           ({**d.to_block(), "radius_m": "far"}, "radius_m must be a number")]
    for block, message in bad:
        with pytest.raises(UserError, match=message) as e:
            DrivingDomain.from_block(block)
        assert "\n" not in str(e.value)


def test_the_served_ood_is_the_larger_of_the_density_and_the_domain():
    from risk_plugin.model.familiarity import Familiarity, GaussianFit

    fit = GaussianFit(np.zeros(2), np.eye(2)[:1], np.ones(1), 1.0, 1.0)  # d2 = |x|^2
    fam = Familiarity({"fused": fit}, {"domain": _domain().to_block()})
    x = np.asarray([[0.5, 0.0], [2.0, 0.0], [0.0, 0.0]])
    assert fam.ood({"fused": x, "domain": np.asarray([0.0, 0.0, 3.0])}).tolist() == pytest.approx([0.25, 4.0, 3.0])
    with pytest.raises(UserError, match="domain features that these features lack"):
        fam.ood({"fused": x})
    assert Familiarity({"fused": fit}, {}).domain is None
