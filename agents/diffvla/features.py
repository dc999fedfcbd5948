"""DiffVLA's inputs and labels from a `Snapshot` (pure numpy / shapely / PIL, no torch).

`features_from_snapshot` returns exactly the keys, shapes and dtypes of `config.BATCH_SPEC` (no batch axis);
the labels (`decisions_from_future`, `seg_future`, `seg_target`) follow `config.LABEL_SPEC`. Everything is in
the ego frame at the snapshot's time (x forward, y left, rear-axle origin), converted with `simdrive.frames`.

What a snapshot cannot hold, and how it is filled in:

- The snapshot holds only the *current* navigation command, so the command one-hot of the ego status is the
  current one, repeated in all four history frames.
- The snapshot holds only the *current* objects, so the BEV channels "vehicles 0.5 s / 1.0 s ago" are the
  current boxes moved back along their velocity by 0.5 s / 1.0 s (constant velocity, same heading).
- The perception-noise model (`PerceptionNoise`, off by default) applies to the sparse agent tokens only (the
  detector's output in the paper); the BEV, the camera and all labels use the simulator's ground truth.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass

import numpy as np
import shapely
from PIL import Image, ImageDraw
from simdrive.agents import pdm_closed as pdm

from simdrive.frames import to_local, to_world, wrap_angle
from simdrive.observe import BevFrame, _fill, _fill_area, polyline_runs, resample_polyline
from simdrive.types import Command, MapGeometry, ObjectStates, Route, Snapshot

from .config import (
    AGENT_FEATURES,
    BATCH_SPEC,
    BEV_BEHIND,
    BEV_CHANNELS,
    BEV_RESOLUTION,
    BEV_SIZE,
    CAMERA_SIZE,
    HISTORY_FRAMES,
    LATERAL,
    LONGITUDINAL,
    MAP_POINTS,
    MAP_TYPES,
    MAP_WINDOW,
    MAX_AGENTS,
    MAX_MAP_ELEMENTS,
    PROMPT_TOKENS,
    SEG_CLASSES,
    SEG_SIZE,
)

BEV_FRAME = BevFrame(BEV_SIZE, BEV_SIZE, BEV_RESOLUTION, BEV_BEHIND)
CAMERA_FRAME = BevFrame(CAMERA_SIZE, CAMERA_SIZE, BEV_SIZE * BEV_RESOLUTION / CAMERA_SIZE, BEV_BEHIND)  # 1 m/px
HISTORY_ROWS = (-16, -11, -6, -1)  # t-1.5, t-1.0, t-0.5, t in the 10 Hz ego history (oldest first)
PAST_OFFSETS = (0.5, 1.0)  # [s] of the "vehicles ... ago" BEV channels
FUTURE_STEPS = (10, 20)  # [10 Hz steps] of the seg future channels (1 s, 2 s)

SOLID_LINES = ("continuous", "continuous_line")
DASHED_LINES = ("striped",)
STOP_TYPES = {"red": "stop_line_red", "yellow": "stop_line_yellow", "green": "stop_line_green"}
CAMERA_STOP = {"red": 6, "yellow": 6, "green": 7}
BEV_INDEX = {name: index for index, name in enumerate(BEV_CHANNELS)}
TYPE_INDEX = {name: index for index, name in enumerate(MAP_TYPES)}

# Senna's decision thresholds
STOP_SPEED = 2.0  # [m/s] top speed over the next 3 s below this: STOP
SPEED_CHANGE = 3.0  # [m/s] speed change at 3 s: ACCELERATE / DECELERATE
TURN_HEADING = 0.5  # [rad] heading change at 4 s: a turn
LANE_CHANGE = 2.0  # [m] move across the ego's own lane (`lane_shifts`) at 4 s: a lane change
LANE_REACH_MARGIN = 20.0  # [m] of lane chain past the farthest plan end, so that its offset is from the lane ahead

assert len(AGENT_FEATURES) == 9 and HISTORY_FRAMES == len(HISTORY_ROWS)
assert SEG_CLASSES == ("drivable", "centerlines", "vehicles", "vehicles_in_1s", "vehicles_in_2s")


# -- perception noise ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PerceptionNoise:
    """The sparse branch's stand-in for a detector: Gaussian position (per axis) and heading noise, missed
    detections, and a range limit (box centre to the ego's rear axle). The defaults turn every part off."""

    position_sigma: float = 0.0  # [m]
    heading_sigma: float = 0.0  # [rad]
    miss_probability: float = 0.0
    range_limit: float = math.inf  # [m]

    @property
    def active(self) -> bool:
        return bool(self.position_sigma > 0 or self.heading_sigma > 0 or self.miss_probability > 0
                    or math.isfinite(self.range_limit))

    def to_dict(self) -> dict:
        return {"position_sigma": self.position_sigma, "heading_sigma": self.heading_sigma,
                "miss_probability": self.miss_probability,
                "range_limit": self.range_limit if math.isfinite(self.range_limit) else None}


def noise_rng(token: str, step: int) -> np.random.Generator:
    """The perception noise's generator of one frame: the same draws in collection and at evaluation."""
    return np.random.default_rng([zlib.crc32(token.encode()), step])


def parse_noise(items) -> PerceptionNoise:
    """`PerceptionNoise` from KEY=VALUE strings (the CLI's `--noise position_sigma=0.3 miss_probability=0.1`)."""
    known = {f.name for f in dataclasses.fields(PerceptionNoise)}
    values = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in known or not value:
            raise ValueError(f"--noise {item!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(known))}")
        values[key] = float(value)
    return PerceptionNoise(**values)


def apply_noise(objects: ObjectStates, ego_pose, noise: PerceptionNoise | None,
                rng: np.random.Generator | None = None) -> ObjectStates:
    """The objects a noisy detector reports. The random draws do not depend on which objects are kept (one
    uniform, two position normals and one heading normal per object, in input order), so equal seeds give
    equal results."""
    if noise is None or not noise.active or len(objects) == 0:
        return objects
    rng = np.random.default_rng(0) if rng is None else rng
    n = len(objects)
    miss = rng.random(n) < noise.miss_probability
    position = rng.normal(size=(n, 2)) * noise.position_sigma
    heading = rng.normal(size=n) * noise.heading_sigma
    distance = np.hypot(*(objects.center - np.asarray(ego_pose, dtype=np.float64)[:2]).T)
    keep = ~miss & (distance <= noise.range_limit)
    return ObjectStates(
        ids=objects.ids[keep], types=objects.types[keep], center=(objects.center + position)[keep],
        heading=wrap_angle(objects.heading + heading)[keep], length=objects.length[keep],
        width=objects.width[keep], velocity=objects.velocity[keep], acceleration=objects.acceleration[keep],
    )


# -- prompt --------------------------------------------------------------------------------------------------
INSTRUCTIONS = {
    Command.LEFT: "turn left at the next junction",
    Command.STRAIGHT: "follow the road",
    Command.RIGHT: "take the exit on the right",
    Command.UNKNOWN: "drive on",
}
MAX_PROMPT_SPEED = 45
_WORDS = sorted({word for text in INSTRUCTIONS.values() for word in text.split()} | {"speed", "m/s"})
PROMPT_VOCAB: tuple[str, ...] = ("<pad>", "<unk>", *_WORDS, *(str(v) for v in range(MAX_PROMPT_SPEED + 1)))
UNK = 1
_WORD_ID = {word: index for index, word in enumerate(PROMPT_VOCAB)}


def prompt_text(command, speed: float) -> str:
    """The navigation instruction for `command` and the ego speed, e.g. 'follow the road speed 24 m/s'."""
    value = int(np.clip(round(float(speed)), 0, MAX_PROMPT_SPEED)) if np.isfinite(speed) else 0
    return f"{INSTRUCTIONS[Command(int(command))]} speed {value} m/s"


def tokenize(text: str) -> np.ndarray:
    """(PROMPT_TOKENS,) int64 ids of the lower-cased words (unknown: '<unk>'), cut to length, padded with 0."""
    ids = [_WORD_ID.get(word, UNK) for word in text.lower().split()][:PROMPT_TOKENS]
    tokens = np.zeros(PROMPT_TOKENS, np.int64)
    tokens[: len(ids)] = ids
    return tokens


def detokenize(tokens) -> str:
    return " ".join(PROMPT_VOCAB[int(t)] for t in tokens if int(t) != 0)


# -- geometry helpers ----------------------------------------------------------------------------------------
def _rect_pieces(points: np.ndarray, window) -> list[np.ndarray]:
    """The runs of an ego-frame polyline (P, 2) inside the rectangle `window` (x_min, x_max, y_min, y_max),
    each extended to the rectangle's edge on the segments that cross it (Liang-Barsky)."""
    x0, x1, y0, y1 = window
    inside = (points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)
    return polyline_runs(points, inside, lambda outside, point: _enter(outside, point, window))


def _enter(outside: np.ndarray, inside: np.ndarray, window) -> np.ndarray:
    """The point where the segment outside -> inside enters the rectangle."""
    x0, x1, y0, y1 = window
    d = inside - outside
    t = 0.0
    for p, q in ((-d[0], outside[0] - x0), (d[0], x1 - outside[0]), (-d[1], outside[1] - y0),
                 (d[1], y1 - outside[1])):
        if p < 0:
            t = max(t, q / p)
    return outside + min(t, 1.0) * d


def _near(points: np.ndarray, pose, radius: float) -> np.ndarray:
    """The contiguous index range of a world polyline whose points lie within a box of `radius` around the pose
    (one extra point each side), so that long lanes are not transformed whole."""
    mask = (np.abs(points[:, 0] - pose[0]) <= radius) & (np.abs(points[:, 1] - pose[1]) <= radius)
    hits = np.flatnonzero(mask)
    if len(hits) == 0:
        return points[:0]
    return points[max(hits[0] - 1, 0): hits[-1] + 2]


_WINDOW_RADIUS = float(np.hypot(max(abs(v) for v in MAP_WINDOW[:2]), max(abs(v) for v in MAP_WINDOW[2:]))) + 1.0


def _line_kind(line_type: str) -> str | None:
    if line_type in SOLID_LINES:
        return "solid_line"
    if line_type in DASHED_LINES:
        return "dashed_line"
    return None


def _lines_of(world_map: MapGeometry):
    """[(lane, side, kind)] of the drawn boundary lines, each shared boundary once: a lane's right line is left
    out when its right neighbour draws its own left line there."""
    lanes = {lane.id: lane for lane in world_map.lanes}
    result = []
    for lane in world_map.lanes:
        kind = _line_kind(lane.left_line)
        if kind:
            result.append((lane.left_boundary, kind))
        kind = _line_kind(lane.right_line)
        neighbour = lanes.get(lane.right_neighbour) if lane.right_neighbour else None
        if kind and not (neighbour is not None and _line_kind(neighbour.left_line)):
            result.append((lane.right_boundary, kind))
    return result


_LINES_CACHE: dict[int, tuple] = {}


def _map_lines(world_map: MapGeometry):
    key = id(world_map.lanes)  # the lanes tuple is shared by every signal-state copy of a map
    cached = _LINES_CACHE.get(key)
    if cached is None or cached[0] is not world_map.lanes:
        if len(_LINES_CACHE) > 64:
            _LINES_CACHE.clear()
        cached = _LINES_CACHE[key] = (world_map.lanes, _lines_of(world_map))
    return cached[1]


def _map_pieces(snapshot: Snapshot):
    """All map pieces in MAP_WINDOW: [(sort key, type name, ego-frame points)], unsorted."""
    pose = snapshot.ego_pose
    world_map = snapshot.map
    entries = []

    def add(points_world, kind, ident):
        near = _near(points_world, pose, _WINDOW_RADIUS)
        if len(near) < 2:
            return
        for index, piece in enumerate(_rect_pieces(to_local(near, pose), MAP_WINDOW)):
            distance = float(np.min(np.hypot(piece[:, 0], piece[:, 1])))
            entries.append(((kind != "route", distance, TYPE_INDEX[kind], ident, index), kind, piece))

    add(snapshot.route.centerline, "route", "")
    for lane in world_map.lanes:
        add(lane.centerline, "centerline", lane.id)
    for number, (points, kind) in enumerate(_map_lines(world_map)):
        add(points, kind, f"line{number:05d}")
    states = dict(world_map.signal_states)
    for number, stop in enumerate(world_map.stop_lines):
        add(stop.line, STOP_TYPES[states.get(stop.signal_id, "red")], f"stop{number:05d}")
    return entries


# -- rasters -------------------------------------------------------------------------------------------------
def _draw_line(draw: ImageDraw.ImageDraw, frame: BevFrame, local: np.ndarray, value: int, width: int = 1) -> None:
    pixels = frame.to_pixels(local) - 0.5
    draw.line(pixels.ravel().tolist(), fill=value, width=width)


def _boxes_near(objects: ObjectStates, pose, radius: float) -> np.ndarray:
    if len(objects) == 0:
        return np.zeros((0, 4, 2))
    near = np.hypot(*(objects.center - pose[:2]).T) <= radius + np.hypot(objects.length, objects.width) / 2
    return objects.corners()[near]


def _channel(frame: BevFrame) -> tuple[Image.Image, ImageDraw.ImageDraw]:
    image = Image.new("L", (frame.width, frame.height), 0)
    return image, ImageDraw.Draw(image)


def _route_polygons(world_map: MapGeometry, window) -> list:
    box = shapely.box(*window)
    return [lane.polygon for lane in world_map.lanes if lane.on_route and shapely.intersects(lane.polygon, box)]


def boxes_raster(objects: ObjectStates, ego_pose, frame: BevFrame = BEV_FRAME) -> np.ndarray:
    """(H, W) uint8 {0, 1}: the boxes of `objects` in the ego frame of `ego_pose`."""
    image, draw = _channel(frame)
    for corners in _boxes_near(objects, np.asarray(ego_pose, dtype=np.float64), frame.radius):
        _fill(draw, frame, ego_pose, corners, 1)
    return np.asarray(image, dtype=np.uint8)


def _shifted(objects: ObjectStates, seconds: float) -> ObjectStates:
    return ObjectStates(ids=objects.ids, types=objects.types, center=objects.center - seconds * objects.velocity,
                        heading=objects.heading, length=objects.length, width=objects.width,
                        velocity=objects.velocity, acceleration=objects.acceleration)


def _rasters(snapshot: Snapshot, pieces) -> tuple[np.ndarray, np.ndarray]:
    """The (10, 128, 128) uint8 BEV and the (64, 64) uint8 camera."""
    pose = snapshot.ego_pose
    world_map = snapshot.map
    r = BEV_FRAME.radius
    window = (pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r)
    states = dict(world_map.signal_states)
    bev = np.zeros((len(BEV_CHANNELS), BEV_SIZE, BEV_SIZE), np.uint8)
    layers = {name: _channel(CAMERA_FRAME) for name in ("road", "route", "lines", "stop", "vehicles", "ego")}

    image, draw = _channel(BEV_FRAME)
    _fill_area(draw, BEV_FRAME, pose, world_map.drivable_area, window)
    _fill_area(layers["road"][1], CAMERA_FRAME, pose, world_map.drivable_area, window)
    bev[BEV_INDEX["drivable"]] = np.asarray(image)

    image, draw = _channel(BEV_FRAME)
    for polygon in _route_polygons(world_map, window):
        _fill_area(draw, BEV_FRAME, pose, polygon, window)
        _fill_area(layers["route"][1], CAMERA_FRAME, pose, polygon, window)
    bev[BEV_INDEX["route"]] = np.asarray(image)

    lines = {name: _channel(BEV_FRAME) for name in ("solid_lines", "dashed_lines", "centerlines", "red_stop_lines")}
    for _, kind, piece in pieces:
        if kind == "centerline":
            _draw_line(lines["centerlines"][1], BEV_FRAME, piece, 1)
        elif kind in ("solid_line", "dashed_line"):
            _draw_line(lines["solid_lines" if kind == "solid_line" else "dashed_lines"][1], BEV_FRAME, piece, 1)
            _draw_line(layers["lines"][1], CAMERA_FRAME, piece, 1)
    for stop in world_map.stop_lines:
        state = states.get(stop.signal_id, "red")
        local = to_local(stop.line, pose)
        if state in ("red", "yellow"):
            _draw_line(lines["red_stop_lines"][1], BEV_FRAME, local, 1, width=3)
        _draw_line(layers["stop"][1], CAMERA_FRAME, local, CAMERA_STOP.get(state, 6), width=2)
    for name, (image, _) in lines.items():
        bev[BEV_INDEX[name]] = np.asarray(image)

    objects = snapshot.objects
    boxes = _boxes_near(objects, pose, r)
    image, draw = _channel(BEV_FRAME)
    for corners in boxes:
        _fill(draw, BEV_FRAME, pose, corners, 1)
        _fill(layers["vehicles"][1], CAMERA_FRAME, pose, corners, 1)
    bev[BEV_INDEX["vehicles"]] = np.asarray(image)
    for seconds, name in zip(PAST_OFFSETS, ("vehicles_0.5s_ago", "vehicles_1.0s_ago"), strict=True):
        bev[BEV_INDEX[name]] = boxes_raster(_shifted(objects, seconds), pose) if len(objects) else 0

    ego = snapshot.ego
    corners = ego.corners()
    image, draw = _channel(BEV_FRAME)
    for row in _history_rows(len(ego)):
        _fill(draw, BEV_FRAME, pose, corners[row], 1)
    bev[BEV_INDEX["ego_past"]] = np.asarray(image)
    _fill(layers["ego"][1], CAMERA_FRAME, pose, corners[-1], 1)
    camera = np.zeros((CAMERA_SIZE, CAMERA_SIZE), np.uint8)
    for name, value in (("road", 1), ("route", 2), ("lines", 3), ("stop", None), ("vehicles", 4), ("ego", 5)):
        layer = np.asarray(layers[name][0])
        camera = np.where(layer > 0, layer if value is None else np.uint8(value), camera)
    return bev, camera


def _history_rows(length: int) -> np.ndarray:
    """Indices of the 4 history frames in an ego history of `length` rows (a short one repeats its oldest)."""
    return np.maximum(np.array(HISTORY_ROWS) + length, 0)


# -- features ------------------------------------------------------------------------------------------------
def ego_status(snapshot: Snapshot) -> np.ndarray:
    """(32,) float32: per frame (oldest first) velocity (2, own body frame), acceleration (2), and the current
    command's one-hot (4) (the snapshot holds only the current command)."""
    ego = snapshot.ego
    rows = _history_rows(len(ego))
    one_hot = np.zeros((len(rows), 4))
    one_hot[:, int(snapshot.command)] = 1.0
    return np.concatenate([ego.velocity[rows], ego.acceleration[rows], one_hot], axis=1).ravel().astype(np.float32)


def current_speed(status):
    """(...,) the current speed from `ego_status` rows (...,  32): the norm of the newest frame's velocity."""
    return status[..., -8:-6].norm(dim=-1) if hasattr(status, "norm") else np.linalg.norm(status[..., -8:-6], axis=-1)


def agent_rows(objects: ObjectStates, ego_pose) -> np.ndarray:
    """(MAX_AGENTS, 9) float32: the nearest objects (box centre to rear axle, ties by id) in the ego frame."""
    result = np.zeros((MAX_AGENTS, len(AGENT_FEATURES)), np.float32)
    if len(objects) == 0:
        return result
    pose = np.asarray(ego_pose, dtype=np.float64)
    xy = to_local(objects.center, pose)
    distance = np.hypot(xy[:, 0], xy[:, 1])
    order = np.lexsort((objects.ids, distance))[:MAX_AGENTS]
    heading = objects.heading[order] - pose[2]
    velocity = to_local(objects.velocity[order] + pose[:2], pose)  # rotation only
    result[: len(order)] = np.column_stack([
        xy[order], np.cos(heading), np.sin(heading), velocity, objects.length[order], objects.width[order],
        np.ones(len(order)),
    ])
    return result


def features_from_snapshot(snapshot: Snapshot, noise: PerceptionNoise | None = None,
                           rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """The model inputs of one snapshot: exactly `BATCH_SPEC`'s keys, shapes and dtypes (no batch axis)."""
    pose = snapshot.ego_pose
    pieces = _map_pieces(snapshot)
    pieces.sort(key=lambda entry: entry[0])
    map_points = np.zeros((MAX_MAP_ELEMENTS, MAP_POINTS, 2), np.float32)
    map_types = np.zeros(MAX_MAP_ELEMENTS, np.int64)
    map_mask = np.zeros(MAX_MAP_ELEMENTS, bool)
    for row, (_, kind, piece) in enumerate(pieces[:MAX_MAP_ELEMENTS]):
        map_points[row] = resample_polyline(piece, MAP_POINTS)
        map_types[row] = TYPE_INDEX[kind]
        map_mask[row] = True
    bev, camera = _rasters(snapshot, pieces)
    features = {
        "ego_status": ego_status(snapshot),
        "command": np.int64(int(snapshot.command)),
        "agents": agent_rows(apply_noise(snapshot.objects, pose, noise, rng), pose),
        "map_points": map_points,
        "map_types": map_types,
        "map_mask": map_mask,
        "bev": bev.astype(np.float32),
        "camera": camera.astype(np.int64),
        "prompt": tokenize(prompt_text(snapshot.command, snapshot.ego.velocity[-1, 0])),
    }
    return {key: np.asarray(features[key], dtype=dtype) for key, (_, dtype) in BATCH_SPEC.items()}


# -- labels --------------------------------------------------------------------------------------------------
def polyline_offsets(line, xy) -> np.ndarray:
    """Signed lateral offsets (left positive) of points (K, 2) from a polyline (P, 2): from its nearest segment
    (beyond an end, from the end segment's line)."""
    line = np.asarray(line, dtype=np.float64)
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    start, along = line[:-1], np.diff(line, axis=0)
    length2 = np.maximum((along * along).sum(axis=1), 1e-12)
    rel = xy[:, None, :] - start[None]  # (K, S, 2)
    t = np.clip((rel * along).sum(axis=-1) / length2, 0.0, 1.0)
    nearest = np.argmin(((rel - t[..., None] * along) ** 2).sum(axis=-1), axis=1)
    d, r = along[nearest], rel[np.arange(len(xy)), nearest]
    return (d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0]) / np.sqrt(length2[nearest])


@dataclass(frozen=True)
class _EgoAt:
    """What PDM-Closed's lane lookups (`current_lane`, `lane_chain`) read of a snapshot, for any ego pose."""

    map: MapGeometry
    route: Route
    ego_pose: np.ndarray


def lane_shifts(world_map: MapGeometry, route: Route, ego_pose, ends) -> np.ndarray:
    """[m] (K,) how far K plan endpoints (K, 2) in the ego frame end left (positive) of where the ego is in its own
    lane: their offsets from the centerline of the ego's lane and the successors PDM-Closed drives on, less the
    ego's (the route's centerline where no lane heads the ego's way). The route alone would not do: at exits and
    where its lanes jump between lane indices it leaves the lane the ego keeps, and the offset from it changes
    while the ego drives straight on."""
    at = _EgoAt(world_map, route, np.asarray(ego_pose, dtype=np.float64))
    ends = np.atleast_2d(np.asarray(ends, dtype=np.float64))
    lane = pdm.current_lane(at)
    if lane is None:
        line = route.centerline
    else:
        reach = float(np.hypot(ends[:, 0], ends[:, 1]).max()) + LANE_REACH_MARGIN
        _, line, station, *_ = pdm.lane_chain(at, lane, reach)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
        line = line[: max(2, int(np.searchsorted(arc, station + reach)) + 1)]  # its last lane may run on far
    offsets = polyline_offsets(line, np.concatenate([at.ego_pose[None, :2], to_world(ends, at.ego_pose)]))
    return offsets[1:] - offsets[0]


def _lateral(turn, shift) -> np.ndarray:
    """LATERAL indices from the heading change at 4 s and the move across the ego's lane (`lane_shifts`)."""
    return np.where(turn >= TURN_HEADING, LATERAL.index("LEFT_TURN"),
                    np.where(turn <= -TURN_HEADING, LATERAL.index("RIGHT_TURN"),
                             np.where(shift >= LANE_CHANGE, LATERAL.index("LEFT_CHANGE"),
                                      np.where(shift <= -LANE_CHANGE, LATERAL.index("RIGHT_CHANGE"),
                                               LATERAL.index("STRAIGHT")))))


def decisions_from_future(future_poses, speed_now: float, world_map: MapGeometry, route: Route,
                          ego_pose) -> tuple[int, int]:
    """(longitudinal, lateral) indices into LONGITUDINAL / LATERAL of a future (8, 3) in the ego frame, after
    Senna: STOP below 2 m/s top speed over 3 s; ACCELERATE / DECELERATE on a >= 3 m/s change at 3 s; a turn on
    a heading change >= 0.5 rad at 4 s, else a lane change on a >= 2 m move across the ego's own lane
    (`lane_shifts`)."""
    poses = np.asarray(future_poses, dtype=np.float64)
    points = np.concatenate([np.zeros((1, 2)), poses[:, :2]])
    speeds = np.hypot(*np.diff(points, axis=0).T) / 0.5  # v_1 .. v_8
    if max(float(speed_now), float(np.max(speeds[:6]))) < STOP_SPEED:
        longitudinal = "STOP"
    elif speeds[5] - speed_now >= SPEED_CHANGE:
        longitudinal = "ACCELERATE"
    elif speeds[5] - speed_now <= -SPEED_CHANGE:
        longitudinal = "DECELERATE"
    else:
        longitudinal = "KEEP"
    turn = wrap_angle(poses[-1:, 2])
    lateral = _lateral(turn, lane_shifts(world_map, route, ego_pose, poses[-1:, :2]))
    return LONGITUDINAL.index(longitudinal), int(lateral[0])


def plan_decisions(candidates, speed_now: float, world_map: MapGeometry, route: Route,
                   ego_pose) -> tuple[np.ndarray, np.ndarray]:
    """(longitudinal (K,), lateral (K,)) indices of what K candidate plans (K, 8, 3) in the ego frame do, the
    labels' rules read as a plan: STOP when the plan ends below 2 m/s (the labels' STOP also needs the ego
    slow now, which a plan cannot change); the speed change at 3 s, the heading at 4 s and the move across
    the ego's lane as in `decisions_from_future`."""
    poses = np.asarray(candidates, dtype=np.float64)
    points = np.concatenate([np.zeros((len(poses), 1, 2)), poses[..., :2]], axis=1)
    speeds = np.linalg.norm(np.diff(points, axis=1), axis=-1) / 0.5  # (K, 8)
    change = speeds[:, 5] - float(speed_now)
    longitudinal = np.where(speeds[:, -1] < STOP_SPEED, LONGITUDINAL.index("STOP"),
                            np.where(change >= SPEED_CHANGE, LONGITUDINAL.index("ACCELERATE"),
                                     np.where(change <= -SPEED_CHANGE, LONGITUDINAL.index("DECELERATE"),
                                              LONGITUDINAL.index("KEEP"))))
    lateral = _lateral(wrap_angle(poses[:, -1, 2]), lane_shifts(world_map, route, ego_pose, poses[:, -1, :2]))
    return longitudinal, lateral


def _max_pool(raster: np.ndarray, size: int = SEG_SIZE) -> np.ndarray:
    """Max-pool the last two axes (H, W) down to (size, size)."""
    *lead, h, w = raster.shape
    return raster.reshape(*lead, size, h // size, size, w // size).max(axis=(-3, -1))


def seg_future(objects_future_1s: ObjectStates, objects_future_2s: ObjectStates, ego_pose) -> np.ndarray:
    """(2, 32, 32) uint8 {0, 1}: where vehicles are 1 s and 2 s later, in the current ego frame (rendered at
    128 x 128 and max-pooled, like the other seg targets)."""
    return np.stack([_max_pool(boxes_raster(objects, ego_pose)) for objects in (objects_future_1s,
                                                                                 objects_future_2s)])


def seg_target(bev, future) -> np.ndarray:
    """(5, 32, 32) float32 per SEG_CLASSES from a BEV (10, 128, 128) and a seg future (2, 32, 32); leading batch
    axes are allowed on both."""
    bev = np.asarray(bev)
    channels = [BEV_INDEX["drivable"], BEV_INDEX["centerlines"], BEV_INDEX["vehicles"]]
    pooled = _max_pool(bev[..., channels, :, :])
    return np.concatenate([pooled.astype(np.float32), np.asarray(future, dtype=np.float32)], axis=-3)


__all__ = [
    "PerceptionNoise", "apply_noise", "features_from_snapshot", "ego_status", "current_speed", "plan_decisions",
    "agent_rows", "PROMPT_VOCAB",
    "prompt_text", "tokenize", "detokenize", "decisions_from_future", "lane_shifts", "polyline_offsets", "seg_future",
    "seg_target", "boxes_raster", "BEV_FRAME", "CAMERA_FRAME", "FUTURE_STEPS",
]
