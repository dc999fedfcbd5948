import numpy as np
import pytest
from simdrive.agents import load_agent
from simdrive.agents.pdm_closed import (
    EGO_FRONT,
    LATERAL_OFFSETS,
    SIDES,
    SPEED_FRACTIONS,
    PDMClosedAgent,
    current_lane,
    ego_state,
    plans_in_ego_frame,
    project_on_polyline,
    propose,
    score_proposals,
)
from simdrive.scenarios import scene

from simdrive import frames
from simdrive.rollout import agent_observation, run_closed_loop
from simdrive.tracker import track_plan, track_plans
from simdrive.world import World


def _lane_point(snapshot, lane, ahead):
    """World point and heading on `lane`'s centerline `ahead` metres past the ego's station."""
    points = lane.centerline
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    d = np.hypot(*(points - snapshot.ego_pose[:2]).T)
    s = arc[int(np.argmin(d))] + ahead
    point = np.array([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])])
    heading = float(np.interp(s, arc, np.unwrap(lane.direction)))
    return point, heading


def _place_stopped(world, ahead, keep_others=True):
    """Move one traffic vehicle to `ahead` metres in front of the ego in its lane and stop it there."""
    snapshot = world.snapshot()
    lane = current_lane(snapshot)
    point, heading = _lane_point(snapshot, lane, ahead)
    others = world.road.vehicles[1:]
    vehicle = others[0]
    vehicle.position = frames.points_to_hw(point)
    vehicle.heading = float(frames.heading_to_hw(heading))
    vehicle.speed = vehicle.target_speed = 0.0
    vehicle.enable_lane_change = False
    if not keep_others:
        world.road.vehicles = [world.ego, vehicle]
        world.road.objects = []
    return vehicle, lane


def _plan(agent, snapshot):
    return agent.plan(agent_observation(snapshot, agent))


def test_registered():
    agent = load_agent("pdm_closed")
    assert isinstance(agent, PDMClosedAgent) and agent.privileged and agent.inputs == frozenset()


def _middle_lane_snapshot():
    """A highway snapshot whose ego drives in a middle lane (both neighbours exist)."""
    for seed in range(1000, 1010):
        snapshot = World.build("highway_dense", seed).snapshot()
        lane = current_lane(snapshot)
        if lane.left_neighbour and lane.right_neighbour:
            return snapshot, lane
    raise AssertionError("no highway_dense seed starts the ego in a middle lane")


def test_proposal_layout_on_a_highway():
    snapshot, lane = _middle_lane_snapshot()
    proposals = propose(snapshot)
    assert len(proposals) == 3 * len(LATERAL_OFFSETS) * len(SPEED_FRACTIONS) == 45
    layout = [(p.side, p.offset, p.speed_fraction) for p in proposals]
    assert layout == [(s, o, f) for s in SIDES for o in LATERAL_OFFSETS for f in SPEED_FRACTIONS]
    first_lane = {p.side: p.path.lane_ids[0] for p in proposals}
    assert first_lane == {"current": lane.id, "left": lane.left_neighbour, "right": lane.right_neighbour}
    for p in proposals:
        assert p.poses.shape == (41, 3) and np.all(np.diff(p.stations) >= 0)
        assert np.isclose(p.target_speed, p.speed_fraction * 30.0)
        assert np.linalg.norm(p.poses[0, :2] - snapshot.ego_pose[:2]) < 0.05  # paths start at the ego


def test_idm_stops_behind_a_stopped_object_without_touching_it():
    world = World.build("intersection", 1000)  # ego at ~7.5 m/s on a straight approach
    vehicle, lane = _place_stopped(world, ahead=18.0)
    snapshot = world.snapshot()
    index = list(snapshot.objects.ids).index(vehicle.simdrive_id)
    obstacle_back = None
    for p in propose(snapshot):
        if p.side != "current" or p.offset != 0.0:
            continue
        if obstacle_back is None:
            centre = snapshot.objects.center[index]
            s = p.path.arc[int(np.argmin(np.hypot(*(p.path.points - centre).T)))]
            obstacle_back = s - snapshot.objects.length[index] / 2
        gap = obstacle_back - (p.stations + EGO_FRONT)
        assert gap.min() > 0.5, (p.speed_fraction, gap.min())
        assert p.speeds[-1] < 1.0 and gap[-1] < 5.0  # (almost) stopped, close behind it
    assert obstacle_back is not None


def test_idm_stops_before_a_dead_end():
    world = World.build("intersection", 1000)
    lane = world.map.lane("il2:o2:0")  # an exit road without successors
    assert not lane.successors
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(lane.centerline, axis=0).T))])
    s = arc[-1] - 20.0
    x, y = np.interp(s, arc, lane.centerline[:, 0]), np.interp(s, arc, lane.centerline[:, 1])
    world.place_ego([x, y, float(np.interp(s, arc, lane.direction))], speed=6.0)
    snapshot = world.snapshot()
    proposals = propose(snapshot)
    assert {p.path.lane_ids[0] for p in proposals} == {"il2:o2:0"}
    for p in proposals:
        assert np.isfinite(p.path.stop_station)
        assert p.stations[-1] + EGO_FRONT < p.path.stop_station
    fastest = [p for p in proposals if p.offset == 0.0][-1]
    assert fastest.speeds[-1] < 1.0 and fastest.path.stop_station - fastest.stations[-1] - EGO_FRONT < 5.0


def test_empty_road_keeps_the_lane_near_the_speed_limit():
    world = World.build("highway_sparse", 1000)
    world.road.vehicles = [world.ego]
    world.road.objects = []
    snapshot = world.snapshot()
    agent = PDMClosedAgent()
    plan = _plan(agent, snapshot)
    proposals, scored = agent.last
    best = proposals[scored.best]
    lane = current_lane(snapshot)
    assert best.path.lane_ids[0] == lane.id and best.speed_fraction == 1.0
    limit = lane.speed_limit
    v0 = snapshot.ego.speed[-1]
    assert v0 + 1.5 < best.speeds[-1] <= limit  # accelerating towards the limit
    final = frames.poses_to_world(plan.poses[-1:], snapshot.ego_pose)[0]
    _, _, distance = _project(lane, final[:2])
    assert distance < 0.5  # on (or converging onto) the lane's centerline
    assert abs(float(frames.wrap_angle(final[2] - lane.direction[0]))) < 0.05


def _project(lane, xy):
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(lane.centerline, axis=0).T))])
    return project_on_polyline(lane.centerline, arc, xy)


def test_stopped_vehicle_ahead_changes_lane_or_stops_without_collision():
    world = World.build("highway_sparse", 1000)
    _place_stopped(world, ahead=70.0, keep_others=False)
    agent = PDMClosedAgent()
    start_lane = current_lane(world.snapshot()).id
    for _ in range(16):  # 8 s closed loop
        snapshot = world.snapshot()
        plan = _plan(agent, snapshot)
        world.execute(plan, 5)
        assert not world.crashed
    final_lane = current_lane(world.snapshot()).id
    assert final_lane != start_lane or world.ego.speed < 0.5


def test_deterministic():
    snapshot = World.build("merge", 1001).snapshot()
    a, b = PDMClosedAgent(), PDMClosedAgent()
    first = _plan(a, snapshot)
    assert np.array_equal(first.poses, _plan(b, snapshot).poses)
    assert np.array_equal(first.poses, _plan(a, snapshot).poses)
    assert np.array_equal(a.last[1].scores, b.last[1].scores)


def test_vectorised_tracker_matches_track_plan():
    snapshot = World.build("roundabout", 1000).snapshot()
    proposals = propose(snapshot)
    plans = plans_in_ego_frame(snapshot, proposals)
    state = ego_state(snapshot)
    batched = track_plans(state, plans)
    single = np.stack([track_plan(state, plan) for plan in plans])
    assert np.allclose(batched, single, atol=1e-9)


def test_ep_is_relative_to_the_best_proposal():
    snapshot = World.build("exit", 1000).snapshot()
    proposals = propose(snapshot)
    scored = score_proposals(snapshot, proposals)
    ep = scored.submetrics["ego_progress"]
    multiplicative = np.prod([np.nan_to_num(scored.submetrics[n], nan=1.0) for n in (
        "no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
        "traffic_light_compliance")], axis=0)
    ok = multiplicative > 0
    assert np.isclose(ep[ok].max(), 1.0)
    assert np.isclose(scored.scores.max(), scored.scores[scored.best])
    assert scored.best == int(np.flatnonzero(scored.scores == scored.scores.max())[0])  # ties: earliest


@pytest.mark.parametrize("token", ["highway_dense-001000", "merge-001000", "intersection-001000",
                                   "roundabout-001000", "exit-001004"])
def test_closed_loop_no_collision_no_offroad(token):
    result = run_closed_loop(scene(token), PDMClosedAgent())
    assert result.collision_step is None
    assert result.offroad_step is None
    assert result.progress > 50.0
