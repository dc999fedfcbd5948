"""Static map geometry of a highway-env road network, in simdrive's frame.

Lanes are sampled into polylines and polygons; the drivable area is their union with explicit junction
patches (the convex hull of the ends of every connected lane pair) and a small morphological closing,
because highway-env's junctions leave gaps (roundabout entries meet the ring ~5.6 m apart).
"""

from __future__ import annotations

import numpy as np
import shapely
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from simdrive import frames
from simdrive.types import Lane, MapGeometry, Route

SAMPLE_SPACING = 1.0  # [m] along lanes
JUNCTION_PATCH_LENGTH = 8.0  # [m] of each lane end joined into a junction patch (a flare, as real exits have)
JUNCTION_MAX_GAP = 8.0  # [m] lane ends farther apart than this are not joined
CLOSING_RADIUS = 0.25  # [m] closes slivers between adjacent lane polygons

_LINE_NAMES = {LineType.NONE: "none", LineType.STRIPED: "striped", LineType.CONTINUOUS: "continuous",
               LineType.CONTINUOUS_LINE: "continuous_line"}


def lane_id(index) -> str:
    return f"{index[0]}:{index[1]}:{index[2]}"


def lane_index(identifier: str):
    _from, _to, _id = identifier.split(":")
    return _from, _to, int(_id)


def _stations(length: float, spacing: float = SAMPLE_SPACING) -> np.ndarray:
    count = max(2, int(np.ceil(length / spacing)) + 1)
    return np.linspace(0.0, length, count)


def _sample(lane, stations, lateral_left: float) -> np.ndarray:
    """Points of a highway-env lane at arc lengths `stations` and a lateral offset to the left, simdrive frame."""
    r = float(frames.lateral_to_hw(lateral_left))
    return frames.points_from_hw(np.array([lane.position(s, r) for s in stations]))


def lane_polygon(lane, start: float = 0.0, end: float | None = None) -> shapely.Polygon:
    end = lane.length if end is None else end
    stations = np.linspace(start, end, max(2, int(np.ceil((end - start) / SAMPLE_SPACING)) + 1))
    half = lane.width / 2
    left, right = _sample(lane, stations, half), _sample(lane, stations, -half)
    return shapely.make_valid(shapely.Polygon(np.concatenate([left, right[::-1]])))


def _junction_patches(network: RoadNetwork) -> list[shapely.Geometry]:
    """Convex hulls joining the lane ends that meet at each node: an incoming lane with an outgoing one
    (closes merge/diverge gaps such as the roundabout's), and two outgoing or two incoming lanes (fills
    the wedge where lanes split or join). Joints where one lane simply continues the other are skipped."""
    ends: dict[str, list] = {}  # node -> [(lane, is_incoming)]
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for lane in lanes:
                ends.setdefault(_to, []).append((lane, True))
                ends.setdefault(_from, []).append((lane, False))

    def end_pose(lane, incoming):
        s = lane.length if incoming else 0.0
        return lane.position(s, 0), lane.heading_at(s)

    def piece(lane, incoming):
        if incoming:
            return lane_polygon(lane, max(0.0, lane.length - JUNCTION_PATCH_LENGTH))
        return lane_polygon(lane, 0.0, min(lane.length, JUNCTION_PATCH_LENGTH))

    patches = []
    for members in ends.values():
        for i, (lane_a, in_a) in enumerate(members):
            point_a, heading_a = end_pose(lane_a, in_a)
            for lane_b, in_b in members[i + 1:]:
                point_b, heading_b = end_pose(lane_b, in_b)
                gap = np.linalg.norm(point_a - point_b)
                if gap > JUNCTION_MAX_GAP:
                    continue
                continuous = in_a != in_b and gap < 0.05 and abs(frames.wrap_angle(heading_a - heading_b)) < 0.05
                if not continuous:
                    patches.append(shapely.convex_hull(shapely.union(piece(lane_a, in_a), piece(lane_b, in_b))))
    return patches


def _successors(network: RoadNetwork, index) -> tuple[str, ...]:
    """The lane highway-env continues on for each next road segment (the same index when the lane counts
    match, else the closest lane, as `RoadNetwork.next_lane_given_next_road`), kept only if it starts within
    the junction gap, does not turn back, and starts closer to this lane's end than to any sibling lane's
    end (so that a lane does not "continue" sideways into a lane its neighbour leads to)."""
    _from, _to, _id = index
    siblings = network.graph[_from][_to]
    ends = [lane.position(lane.length, 0) for lane in siblings]
    end, end_heading = ends[_id], siblings[_id].heading_at(siblings[_id].length)
    found = []
    for _next, lanes in network.graph.get(_to, {}).items():
        j = _id if len(lanes) == len(siblings) else min(range(len(lanes)), key=lambda k: lanes[k].distance(end))
        start = lanes[j].position(0, 0)
        gaps = [np.linalg.norm(start - e) for e in ends]
        turn = frames.wrap_angle(lanes[j].heading_at(0) - end_heading)
        # highway-env's intersection exits double as entries: a U-turn "successor" is none
        if gaps[_id] <= JUNCTION_MAX_GAP and abs(turn) < np.pi / 2 and gaps[_id] <= min(gaps) + 1e-9:
            found.append(lane_id((_to, _next, j)))
    return tuple(found)


def build_map(network: RoadNetwork, route_edges: set[tuple[str, str]], connector_edges) -> MapGeometry:
    lanes = []
    for index in [
        (f, t, i) for f, tos in network.graph.items() for t, ls in tos.items() for i in range(len(ls))
    ]:
        lane = network.get_lane(index)
        stations = _stations(lane.length)
        half = lane.width / 2
        lanes.append(Lane(
            id=lane_id(index),
            centerline=_sample(lane, stations, 0.0),
            left_boundary=_sample(lane, stations, half),
            right_boundary=_sample(lane, stations, -half),
            direction=frames.heading_from_hw([lane.heading_at(s) for s in stations]),
            left_line=_LINE_NAMES[lane.line_types[0]],
            right_line=_LINE_NAMES[lane.line_types[1]],
            width=float(lane.width),
            speed_limit=float(lane.speed_limit),
            on_route=index[:2] in route_edges,
            in_intersection=index[:2] in connector_edges,
            polygon=lane_polygon(lane),
            successors=_successors(network, index),
            left_neighbour=lane_id((*index[:2], index[2] - 1)) if index[2] > 0 else None,
            right_neighbour=lane_id((*index[:2], index[2] + 1)) if index[2] + 1 < len(network.graph[index[0]][index[1]])
            else None,
        ))
    connectors = [lane.polygon for lane in lanes if lane.in_intersection]
    intersections = ()
    if connectors:
        intersections = (shapely.convex_hull(shapely.union_all(connectors)),)
    pieces = [lane.polygon for lane in lanes] + _junction_patches(network) + list(intersections)
    area = shapely.union_all(pieces)
    area = area.buffer(CLOSING_RADIUS, join_style="mitre").buffer(-CLOSING_RADIUS, join_style="mitre")
    area = shapely.union(area, shapely.union_all(pieces))  # the closing never removes road
    shapely.prepare(area)
    return MapGeometry(lanes=tuple(lanes), intersections=intersections, drivable_area=area)


def build_route(network: RoadNetwork, lane_path: list[tuple[str, str, int]]) -> Route:
    """The route along the given lanes, as one centerline polyline with its arc length."""
    points = []
    for index in lane_path:
        lane = network.get_lane(index)
        sampled = _sample(lane, _stations(lane.length), 0.0)
        if points and np.linalg.norm(points[-1][-1] - sampled[0]) < 1e-6:
            sampled = sampled[1:]
        points.append(sampled)
    centerline = np.concatenate(points)
    steps = np.linalg.norm(np.diff(centerline, axis=0), axis=1)
    keep = np.concatenate([[True], steps > 1e-6])
    centerline = centerline[keep]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centerline, axis=0), axis=1))])
    return Route(lane_ids=tuple(lane_id(i) for i in lane_path), centerline=centerline, arc_length=arc)
