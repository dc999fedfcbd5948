"""Frame score formula, human filter, registry and EP reference handling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from metric_helpers import T, const_ego, objects_from, straight_map
from simdrive.metrics import (
    METRIC_NAMES,
    METRICS,
    FrameContext,
    FrameInputs,
    Objects,
    Reference,
    SubMetrics,
    frame_score,
    human_filter,
    reference_from_frame,
    score_frame,
)


def sub(**overrides) -> SubMetrics:
    values = dict.fromkeys(METRIC_NAMES, 1.0)
    values.update(overrides)
    return SubMetrics(**values)


def test_registry_holds_the_nine_metrics():
    assert set(METRICS) >= set(METRIC_NAMES)


def test_frame_score_weights():
    m = sub(ego_progress=0.5, time_to_collision_within_bound=0.0, lane_keeping=0.0)
    assert frame_score(m) == pytest.approx((5 * 0.5 + 0 + 0 + 2 + 2) / 16)


def test_frame_score_multiplicative():
    assert frame_score(sub(driving_direction_compliance=0.5, no_at_fault_collisions=0.5)) == pytest.approx(0.25)
    assert frame_score(sub(traffic_light_compliance=0.0)) == 0.0


def test_frame_score_without_ec_drops_its_weight():
    m = sub(two_frame_extended_comfort=math.nan, history_comfort=0.0)
    assert frame_score(m) == pytest.approx(12 / 14)


def test_human_filter_sets_failed_metrics_to_one_but_never_ec():
    agent = sub(no_at_fault_collisions=0.0, ego_progress=0.3, lane_keeping=0.0, two_frame_extended_comfort=0.0)
    human = sub(no_at_fault_collisions=0.0, ego_progress=0.0, lane_keeping=1.0, two_frame_extended_comfort=0.0)
    f = human_filter(agent, human)
    assert f.no_at_fault_collisions == 1.0 and f.ego_progress == 1.0
    assert f.lane_keeping == 0.0  # the human kept its lane: no filtering
    assert f.two_frame_extended_comfort == 0.0


def test_human_filter_only_exact_zero():
    f = human_filter(
        sub(no_at_fault_collisions=0.5, driving_direction_compliance=0.5),
        sub(no_at_fault_collisions=0.5, driving_direction_compliance=0.5),
    )
    assert f.no_at_fault_collisions == 0.5 and f.driving_direction_compliance == 0.5


def test_score_frame_matches_registry_functions(simple_frame):
    ctx = FrameContext(simple_frame, Reference(60.0, 1.0))
    s = score_frame(simple_frame, reference=Reference(60.0, 1.0))
    for name in METRIC_NAMES:
        a, b = METRICS[name](ctx), getattr(s, name)
        assert (math.isnan(a) and math.isnan(b)) or a == b


def test_reference_from_frame_inputs():
    world = straight_map()
    pdm = FrameInputs(ego=const_ego(5.0), objects=Objects.empty(T), map=world)
    ref = reference_from_frame(pdm)
    assert ref.progress == pytest.approx(20.0) and ref.multiplicative == 1.0
    agent = FrameInputs(ego=const_ego(2.5), objects=Objects.empty(T), map=world)
    assert score_frame(agent, reference=pdm).ego_progress == pytest.approx(0.5)


def test_ep_reference_with_failed_multiplicative_is_ignored():
    world = straight_map()
    # the reference hits a stopped car: its progress counts x 0
    crash = objects_from([("stopped", "vehicle", 15.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.8)])
    pdm = FrameInputs(ego=const_ego(10.0), objects=crash, map=world)
    agent = FrameInputs(ego=const_ego(2.5), objects=crash, map=world)
    assert reference_from_frame(pdm).multiplicative == 0.0
    assert score_frame(agent, reference=pdm).ego_progress == 1.0


def test_partner_order_matters_for_ec():
    import numpy as np
    from simdrive.metrics import EgoStates

    later = const_ego(10.0)
    a = np.zeros(T)
    a[:5] = 3.0  # only the first 5 states of the partner differ
    partner = EgoStates(x=later.x, y=later.y, heading=later.heading, v_lon=later.v_lon, a_lon=a)
    frame = FrameInputs(ego=later, objects=Objects.empty(T), map=straight_map())
    # as the earlier plan its states [5:] are compared: identical -> pass
    assert score_frame(frame, partner=partner, partner_is_earlier=True).two_frame_extended_comfort == 1.0
    # as the later plan its states [:-5] are compared, including the 3 m/s2 states -> fail
    assert score_frame(frame, partner=partner, partner_is_earlier=False).two_frame_extended_comfort == 0.0


def test_multiple_lanes_counts_lane_polygons_only():
    from simdrive.metrics import FrameContext

    world = straight_map(intersections=[[[2.0, -2.0], [30.0, -2.0], [30.0, 2.0], [2.0, 2.0]]])
    # box x in [-1, 4]: half in the intersection polygon, all four corners in lane 0
    in_one_lane = FrameContext(FrameInputs(ego=const_ego(0.0), objects=Objects.empty(T), map=world))
    assert not in_one_lane.areas.multiple_lanes.any()
    assert not in_one_lane.areas.in_intersection.any()  # the centre (x = 1.5) is outside it
    straddling = FrameContext(FrameInputs(ego=const_ego(0.0, y0=2.0), objects=Objects.empty(T), map=world))
    assert straddling.areas.multiple_lanes.all()
    assert not straddling.areas.non_drivable.any()


def test_red_connector_touch_on_boundary_counts():
    # the ego front reaches x = 30 exactly at t = 2.6 s: touching a red connector fails TLC
    world = straight_map(connectors=[[[30.0, -2.0], [40.0, -2.0], [40.0, 2.0], [30.0, 2.0]]], connector_on_route=[True])
    red = np.zeros((T, 1), bool)
    red[26:] = True
    frame = FrameInputs(ego=const_ego(10.0), objects=Objects.empty(T), map=world, red=red)
    assert score_frame(frame).traffic_light_compliance == 0.0
    red[:] = False
    red[:26] = True  # red only while the ego has not reached it
    frame = FrameInputs(ego=const_ego(10.0), objects=Objects.empty(T), map=world, red=red)
    assert score_frame(frame).traffic_light_compliance == 1.0


def test_stage_one_pair_shares_ec():
    from simdrive.metrics import EgoStates, score_pair

    world = straight_map()
    orig_ego = const_ego(10.0)
    a = np.zeros(T)
    a[:5] = 3.0  # differs from orig only in states the pair comparison drops for prev ([5:])
    prev_ego = EgoStates(x=orig_ego.x - 5.0, y=orig_ego.y, heading=orig_ego.heading, v_lon=orig_ego.v_lon, a_lon=a)
    orig = FrameInputs(ego=orig_ego, objects=Objects.empty(T), map=world)
    prev = FrameInputs(ego=prev_ego, objects=Objects.empty(T), map=world)
    s_orig, s_prev = score_pair(orig, prev)
    assert s_orig.two_frame_extended_comfort == s_prev.two_frame_extended_comfort == 1.0
    # swapped roles compare prev[:-5] (with the 3 m/s2 states) against orig[5:]: both fail
    s_prev2, s_orig2 = score_pair(prev, orig)
    assert s_prev2.two_frame_extended_comfort == s_orig2.two_frame_extended_comfort == 0.0
