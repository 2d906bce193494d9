"""Contact kinds, the truth rule and the overlap depth, against geometry worked out by hand.

SUMO's convention throughout: angle clockwise from north, so angle 90 heads east (+x) and angle 0
heads north (+y); the states here are placed by their centre (the front bumper is half a length
ahead of it).
"""
from __future__ import annotations

import math

import pytest

from render.poses import VehicleState, centre_to_front
from risk_plugin.errors import FieldError, UserError
from risk_plugin.sim.contacts import (
    TruthRule,
    check_truth,
    collision_times,
    contact_kind,
    describe_contact,
    first_contacts,
    heading_difference_deg,
    lateral_offset_m,
    relative_speed_mps,
)
from risk_plugin.sim.geometry import overlap_depth

EAST, NORTH, WEST = 90.0, 0.0, 270.0


def car(vid: str, x: float, y: float, angle_deg: float, speed: float, *, length: float = 4.5,
        width: float = 1.8) -> VehicleState:
    """A vehicle whose footprint centre is at (x, y)."""
    fx, fy = centre_to_front(x, y, angle_deg, length)
    return VehicleState(vid, fx, fy, angle_deg, length, width, 1.5, speed, 0.0, (255, 255, 255, 255))


def bike(vid: str, x: float, y: float, angle_deg: float, speed: float) -> VehicleState:
    return car(vid, x, y, angle_deg, speed, length=1.6, width=0.65)


# -- headings, speeds, offsets ----------------------------------------------------------------------

@pytest.mark.parametrize(("a", "b", "expected"), [
    (90.0, 90.0, 0.0),
    (350.0, 10.0, 20.0),    # across north: 10 - (-10)
    (10.0, 350.0, 20.0),
    (0.0, 180.0, 180.0),
    (90.0, 300.0, 150.0),   # |90 - 300| = 210 -> 360 - 210
    (-10.0, 10.0, 20.0),
    (370.0, 10.0, 0.0),
])
def test_heading_difference(a, b, expected):
    assert heading_difference_deg(a, b) == pytest.approx(expected)


def test_relative_speed_of_perpendicular_cars_is_the_hypotenuse():
    # velocities (10, 0) and (0, 8): |(10, -8)| = sqrt(100 + 64)
    a, b = car("a", 0, 0, EAST, 10.0), car("b", 0, 0, NORTH, 8.0)
    assert relative_speed_mps(a, b) == pytest.approx(math.sqrt(164.0))


def test_relative_speed_head_on_adds_and_same_way_subtracts():
    assert relative_speed_mps(car("a", 0, 0, EAST, 10.0), car("b", 20, 0, WEST, 5.0)) == pytest.approx(15.0)
    assert relative_speed_mps(car("a", 0, 0, EAST, 10.0), car("b", 20, 0, EAST, 4.0)) == pytest.approx(6.0)


def test_lateral_offset_is_measured_across_the_heading_of_the_first():
    # a heads north from the origin: b's offset to the side is its x, whatever its y
    a = car("a", 0, 0, NORTH, 5.0)
    assert lateral_offset_m(a, car("b", 0.7, 5.0, NORTH, 5.0)) == pytest.approx(0.7)
    assert lateral_offset_m(a, car("b", -3.2, -8.0, NORTH, 5.0)) == pytest.approx(3.2)
    # a heads east: the offset is b's y
    assert lateral_offset_m(car("a", 0, 0, EAST, 5.0), car("b", 6.0, -1.1, EAST, 5.0)) == pytest.approx(1.1)


# -- kinds ---------------------------------------------------------------------------------------------

def test_nose_to_tail_on_one_lane_is_a_rear_end():
    # follower centre at x = 0, leader's centre 4.2 m ahead: boxes [-2.25, 2.25] and [1.95, 6.45]
    # overlap 0.3 m along x (1.8 m across); relative speed 10 - 4 = 6.
    follower, leader = car("f", 0.0, 0.0, EAST, 10.0), car("l", 4.2, 0.0, EAST, 4.0)
    e = describe_contact(follower, leader, time_s=12.5, source="boxes", vclass="passenger",
                         other_vclass="passenger", lane="e1_0", other_lane="e1_0")
    assert e.kind == "rear_end"
    assert e.relative_speed_mps == pytest.approx(6.0)
    assert e.angle_deg == pytest.approx(0.0)
    assert e.overlap_depth_m == pytest.approx(0.3)
    assert (e.vehicle_id, e.other_id, e.time_s, e.speed_mps, e.other_speed_mps) == ("f", "l", 12.5, 10.0, 4.0)


def test_in_line_means_centre_within_half_the_wider_width():
    # widths 1.8: in line while the leader's centre is less than 0.9 m to the side
    follower = car("f", 0.0, 0.0, EAST, 10.0)
    assert contact_kind(follower, car("l", 4.0, 0.8, EAST, 4.0), lane="e1_0", other_lane="e1_1") == "rear_end"
    assert contact_kind(follower, car("l", 4.0, 1.0, EAST, 4.0), lane="e1_0", other_lane="e1_1") == "side_swipe"
    # a wider truck (2.5 m) ahead: half of it, 1.25 m, is the limit
    truck = car("t", 6.0, 1.0, EAST, 4.0, length=8.0, width=2.5)
    assert contact_kind(follower, truck, lane="e1_0", other_lane="e1_1") == "rear_end"


def test_perpendicular_cars_are_a_crossing():
    a, b = car("a", 0.0, 0.0, EAST, 10.0), car("b", 2.0, -2.0, NORTH, 8.0)
    e = describe_contact(a, b, time_s=3.0, source="boxes", vclass="passenger", other_vclass="passenger",
                         lane=":j_0_0", other_lane=":j_3_0")
    assert e.kind == "crossing"
    assert e.angle_deg == pytest.approx(90.0)
    assert e.relative_speed_mps == pytest.approx(math.sqrt(10.0**2 + 8.0**2))


def test_opposite_headings_are_head_on():
    a, b = car("a", 0.0, 0.0, EAST, 10.0), car("b", 4.0, 0.5, WEST, 5.0)
    assert contact_kind(a, b, lane="e1_0", other_lane="-e1_0") == "head_on"
    assert contact_kind(b, a, lane="-e1_0", other_lane="e1_0") == "head_on"


@pytest.mark.parametrize(("other_angle", "expected"), [
    (90.0 + 29.0, "side_swipe"),   # within 30°: same direction
    (90.0 + 30.0, "side_swipe"),   # 30° itself is still the same direction
    (90.0 + 31.0, "crossing"),
    (90.0 + 150.0, "crossing"),    # 150° itself is still a crossing
    (90.0 + 151.0, "head_on"),
])
def test_angle_boundaries(other_angle, expected):
    # b 3 m to the side (not in line), both fast enough that no touch is possible
    a, b = car("a", 0.0, 0.0, EAST, 10.0), car("b", 0.0, 3.0, other_angle, 10.0)
    assert contact_kind(a, b, lane="e1_0", other_lane="e1_1") == expected


def test_same_heading_side_by_side_is_a_side_swipe_on_one_edge_and_merging_across_edges():
    # centres 3.2 m apart across the heading (> 0.9): not in line
    a, b = car("a", 0.0, 0.0, EAST, 10.0), car("b", 1.0, 3.2, EAST, 7.0)
    assert contact_kind(a, b, lane="e1_0", other_lane="e1_1") == "side_swipe"
    assert contact_kind(a, b, lane=":j_0_0", other_lane="e1_1") == "merging"   # inside a junction
    assert contact_kind(a, b, lane="e1_0", other_lane=":j_0_0") == "merging"
    assert contact_kind(a, b, lane="e1_0", other_lane="e2_0") == "merging"     # another edge
    assert contact_kind(a, b) == "side_swipe"  # lanes unknown


def test_below_walking_speed_is_a_touch_whatever_the_geometry():
    # crossing at 0.6 and 0.8 m/s: |(0.6, -0.8)| = 1.0 < 1.4
    assert contact_kind(car("a", 0, 0, EAST, 0.6), car("b", 2, -2, NORTH, 0.8)) == "touch"
    # head-on at 0.5 each: 1.0
    assert contact_kind(car("a", 0, 0, EAST, 0.5), car("b", 4, 0, WEST, 0.5)) == "touch"
    # nose to tail, both fast, 1.3 apart: 13.0 - 11.7 = 1.3 -> touch; 1.5 apart -> a rear end
    assert contact_kind(car("a", 0, 0, EAST, 13.0), car("b", 4.2, 0, EAST, 11.7)) == "touch"
    assert contact_kind(car("a", 0, 0, EAST, 13.0), car("b", 4.2, 0, EAST, 11.5)) == "rear_end"
    # two bicycles creeping: the touch comes before cyclists_merging
    assert contact_kind(bike("a", 0, 0, EAST, 1.0), bike("b", 1, 0.5, EAST, 0.5),
                        vclass="bicycle", other_vclass="bicycle") == "touch"


def test_two_bicycles_the_same_way_are_cyclists_merging_but_a_bicycle_and_a_car_are_not():
    # headings 10° apart, speeds 5 and 2: relative speed >= 5 - 2 = 3
    a, b = bike("a", 0.0, 0.0, EAST, 5.0), bike("b", 0.5, 0.8, EAST + 10.0, 2.0)
    assert contact_kind(a, b, vclass="bicycle", other_vclass="bicycle", lane="e1_0", other_lane="e1_1") \
        == "cyclists_merging"
    assert contact_kind(a, b, vclass="bicycle", other_vclass="passenger", lane="e1_0", other_lane="e1_1") \
        == "side_swipe"
    # two bicycles at right angles collide
    c = bike("c", 1.0, -1.0, NORTH, 5.0)
    assert contact_kind(a, c, vclass="bicycle", other_vclass="bicycle") == "crossing"


def test_describe_contact_refuses_an_unknown_source():
    a, b = car("a", 0, 0, EAST, 10.0), car("b", 4.2, 0, EAST, 4.0)
    with pytest.raises(ValueError, match="source"):
        describe_contact(a, b, time_s=0.0, source="radar", vclass="passenger", other_vclass="passenger",
                         lane="e1_0", other_lane="e1_0")


# -- overlap depth ----------------------------------------------------------------------------------

def test_overlap_depth_of_axis_aligned_boxes():
    # 4 x 2 boxes: x-extents [-2, 2] and [1.7, 5.7] overlap 0.3, y-extents 2 -> 0.3
    assert overlap_depth((0.0, 0.0, 0.0, 4.0, 2.0), (3.7, 0.0, 0.0, 4.0, 2.0)) == pytest.approx(0.3)
    # side by side: y-extents [-1, 1] and [0.5, 2.5] overlap 0.5, x-extents 4 -> 0.5
    assert overlap_depth((0.0, 0.0, 0.0, 4.0, 2.0), (0.0, 1.5, 0.0, 4.0, 2.0)) == pytest.approx(0.5)
    # apart (1 m gap) and just touching: 0
    assert overlap_depth((0.0, 0.0, 0.0, 4.0, 2.0), (5.0, 0.0, 0.0, 4.0, 2.0)) == 0.0
    assert overlap_depth((0.0, 0.0, 0.0, 4.0, 2.0), (4.0, 0.0, 0.0, 4.0, 2.0)) == pytest.approx(0.0, abs=1e-12)


def test_overlap_depth_of_a_rotated_box():
    # a 2 x 2 square turned 45° at (2.9, 0) reaches sqrt(2) ahead of its centre, into the 4 x 2 box
    # whose front edge is at x = 2: 2 - (2.9 - sqrt(2)) along x; along the square's own axes the
    # overlap is 3/sqrt(2) - (2.9/sqrt(2) - 1) = 1.07, larger.
    depth = overlap_depth((0.0, 0.0, 0.0, 4.0, 2.0), (2.9, 0.0, math.pi / 4, 2.0, 2.0))
    assert depth == pytest.approx(math.sqrt(2) - 0.9)


def test_overlap_depth_when_one_projection_contains_the_other():
    # a 4 x 2 box and the same box turned 90° about the same centre: on x the projections are
    # [-2, 2] and [-1, 1]; to separate them the second must move 2 + 1 = 3 m (on y the same): depth 3
    assert overlap_depth((0.0, 0.0, 0.0, 4.0, 2.0), (0.0, 0.0, math.pi / 2, 4.0, 2.0)) == pytest.approx(3.0)
    # a bicycle (1.6 x 0.65) wholly inside a car's footprint (4.5 x 1.8), 0.3 m left of its axis:
    # across, [-0.025, 0.625] in [-0.9, 0.9]: it leaves by 0.625 + 0.9 or by 0.9 + 0.025 = 0.925 m
    assert overlap_depth((0.0, 0.0, 0.0, 4.5, 1.8), (0.0, 0.3, 0.0, 1.6, 0.65)) == pytest.approx(0.925)


def test_overlap_depth_of_shallow_contacts_is_the_separating_translation():
    # a car 0.4 m into the side of another turned 90°: on x, [-2.25, 2.25] and [1.85, 3.65] overlap
    # 0.4 m, and 0.4 m is also the move that parts them (on y one contains the other, but 1.8 m
    # or 3.15 m, both larger) -> 0.4 by either reading
    assert overlap_depth((0.0, 0.0, 0.0, 4.5, 1.8), (2.75, 0.0, math.pi / 2, 4.5, 1.8)) == pytest.approx(0.4)


# -- the truth rule ----------------------------------------------------------------------------------

def _event(vid: str, t: float, kind: str, source: str = "boxes") -> dict:
    return {"vehicle_id": vid, "time_s": t, "kind": kind, "source": source}


def test_default_rule_counts_crossings_but_not_touches_or_cyclists():
    rule = TruthRule()
    for kind in ("head_on", "crossing", "rear_end", "merging", "side_swipe"):
        assert rule.counts(_event("a", 0.0, kind))
    assert not rule.counts(_event("a", 0.0, "touch"))
    assert not rule.counts(_event("a", 0.0, "cyclists_merging"))
    # a ContactEvent as well as its dict
    touch = describe_contact(car("a", 0, 0, EAST, 0.6), car("b", 2, -2, NORTH, 0.8), time_s=1.0, source="boxes",
                             vclass="passenger", other_vclass="passenger", lane="", other_lane="")
    assert touch.kind == "touch" and not rule.counts(touch)


def test_rule_refuses_an_unknown_kind():
    with pytest.raises(FieldError, match="nope"):
        TruthRule(excluded_kinds=("nope",))


def test_check_truth():
    assert [check_truth(t) for t in ("rule", "sumo", "any")] == ["rule", "sumo", "any"]
    with pytest.raises(UserError, match="nope"):
        check_truth("nope")


def test_collision_times_pick_the_earliest_contact_each_truth_counts():
    events = [
        _event("a", 7.0, "rear_end", source="sumo"),
        _event("a", 5.0, "crossing"),               # the first the rule counts
        _event("a", 3.0, "touch"),                  # the first of all, but a touch
        _event("a", 9.0, "crossing", source="sumo"),
        _event("b", 2.0, "touch"),                  # b only ever touched
        _event("c", 4.0, "touch", source="sumo"),   # SUMO reported a touch: sumo counts it, the rule not
        _event("c", 6.0, "head_on"),
    ]
    out = collision_times(events)
    assert out["rule"] == {"a": 5.0, "c": 6.0}
    assert out["sumo"] == {"a": 7.0, "c": 4.0}
    assert out["any"] == {"a": 3.0, "b": 2.0, "c": 4.0}
    # the order the events come in does not matter
    assert collision_times(events[::-1]) == out


def test_collision_times_with_another_rule_and_contact_events():
    a, b = car("a", 0.0, 0.0, EAST, 10.0), car("b", 2.0, -2.0, NORTH, 8.0)
    crossing = describe_contact(a, b, time_s=5.0, source="boxes", vclass="passenger", other_vclass="passenger",
                                lane="", other_lane="")
    touch = describe_contact(car("a", 0, 0, EAST, 0.6), car("b", 2.0, -2.0, NORTH, 0.8),
                             time_s=3.0, source="boxes", vclass="passenger", other_vclass="passenger",
                             lane="", other_lane="")
    assert (crossing.kind, touch.kind) == ("crossing", "touch")
    everything = TruthRule(excluded_kinds=())
    assert collision_times([crossing, touch], rule=everything)["rule"] == {"a": 3.0}
    no_crossings = TruthRule(excluded_kinds=["crossing", "touch"])
    assert no_crossings.excluded_kinds == ("crossing", "touch")
    assert collision_times([crossing, touch], rule=no_crossings)["rule"] == {}
    assert collision_times([crossing, touch])["rule"] == {"a": 5.0}


def test_first_contacts_match_sumo_reports_within_a_second():
    events = [
        _event("a", 5.0, "crossing"),                 # the boxes saw it first ...
        _event("a", 5.8, "crossing", source="sumo"),  # ... and SUMO 0.8 s later: reported
        _event("b", 2.0, "touch"),
        _event("b", 3.5, "rear_end", source="sumo"),  # 1.5 s later: not the same contact
        _event("c", 4.0, "head_on", source="sumo"),
        _event("c", 4.0, "head_on"),                  # a tie: the boxes' event is the one kept
    ]
    out = {c["vehicle_id"]: c for c in first_contacts(events)}
    assert [(out[v]["time_s"], out[v]["source"], out[v]["sumo_reported"], out[v]["counts"]) for v in "abc"] == [
        (5.0, "boxes", True, True), (2.0, "boxes", False, False), (4.0, "boxes", True, True)]
    assert first_contacts(events, match_s=2.0)[1]["sumo_reported"]
