"""DiffVLA's features, labels and dataset (agents/diffvla/features.py, dataset.py)."""

from __future__ import annotations

import json
import os
import shutil
import zlib

import numpy as np
import pytest
import shapely
from simdrive.agents.diffvla import features as F
from simdrive.agents.diffvla.config import (
    BATCH_SPEC,
    BEV_CHANNELS,
    CAMERA_PALETTE,
    LABEL_SPEC,
    LATERAL,
    LONGITUDINAL,
    MAP_TYPES,
    MAP_WINDOW,
    MAX_AGENTS,
    PROMPT_TOKENS,
    SEG_CLASSES,
)
from simdrive.agents.diffvla.dataset import (
    FIELDS,
    SOURCES,
    DatasetError,
    DiffVLADataset,
    Recovery,
    _perturbed_world,
    _teacher_plan,
    collect,
    collect_scene,
)
from simdrive.scenarios import split_scenes

from simdrive import frames
from simdrive.frames import to_world
from simdrive.types import Command, EgoStates, Lane, MapGeometry, ObjectStates, ObjectType, Route, Snapshot
from simdrive.world import World

os.environ.setdefault("SIMDRIVE_NO_PROGRESS", "1")
CH = {name: index for index, name in enumerate(BEV_CHANNELS)}


# -- a hand-built world: two straight lanes along x (lane "A" at y = 0 on the route, lane "B" at y = 4) -----
def _lane(lane_id, y, left_line, right_line, on_route, base, left=None, right=None) -> Lane:
    x = np.arange(-200.0, 401.0, 1.0)
    local = {k: np.stack([x, np.full_like(x, y + dy)], axis=-1) for k, dy in (("c", 0.0), ("l", 2.0), ("r", -2.0))}
    w = {k: to_world(v, base) for k, v in local.items()}
    return Lane(id=lane_id, centerline=w["c"], left_boundary=w["l"], right_boundary=w["r"],
                direction=np.full(len(x), base[2]), left_line=left_line, right_line=right_line, width=4.0,
                speed_limit=30.0, on_route=on_route, in_intersection=False,
                polygon=shapely.Polygon(np.concatenate([w["l"], w["r"][::-1]])), left_neighbour=left,
                right_neighbour=right)


def _objects(rows, base) -> ObjectStates:
    """rows of (id, x, y, heading, vx) in the base frame."""
    if not rows:
        return ObjectStates.empty()
    rows = np.array(rows, dtype=float)
    heading = rows[:, 3] + base[2]
    velocity = rows[:, 4:5] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return ObjectStates(ids=rows[:, 0].astype(np.int64), types=np.full(len(rows), ObjectType.VEHICLE, np.int8),
                        center=to_world(rows[:, 1:3], base), heading=heading, length=np.full(len(rows), 4.5),
                        width=np.full(len(rows), 2.0), velocity=velocity, acceleration=np.zeros((len(rows), 2)))


def make_snapshot(objects=(), base=(0.0, 0.0, 0.0), history=16, speed=10.0, command=Command.STRAIGHT) -> Snapshot:
    base = np.asarray(base, dtype=float)
    a = _lane("A", 0.0, "striped", "continuous_line", True, base, left="B")
    b = _lane("B", 4.0, "continuous_line", "none", False, base, right="A")
    world_map = MapGeometry(lanes=(a, b), intersections=(), drivable_area=shapely.union(a.polygon, b.polygon))
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(a.centerline, axis=0).T))])
    route = Route(lane_ids=("A",), centerline=a.centerline, arc_length=arc)
    t = np.arange(history) - (history - 1)
    local = np.stack([speed * 0.1 * t, np.zeros(history), np.zeros(history)], axis=-1)
    pose = np.concatenate([to_world(local[:, :2], base), np.full((history, 1), base[2])], axis=1)
    velocity = np.stack([np.arange(history, dtype=float) + 100.0, np.full(history, 0.25)], axis=-1)
    ego = EgoStates(pose=pose, velocity=velocity, acceleration=np.tile([0.5, -0.1], (history, 1)),
                    yaw_rate=np.zeros(history), steering_angle=np.zeros(history), time=0.1 * t)
    return Snapshot(token="hand-000", step=0, ego=ego, objects=_objects(list(objects), base), map=world_map,
                    route=route, command=command)


def _check_spec(values: dict, spec: dict, batch: int | None = None) -> None:
    assert set(values) == set(spec)
    for key, (shape, dtype) in spec.items():
        expected = shape if batch is None else (batch, *shape)
        assert values[key].shape == expected, key
        assert values[key].dtype == np.dtype(dtype), key


def test_features_match_the_batch_spec():
    features = F.features_from_snapshot(make_snapshot([(1, 10.0, 0.0, 0.0, 8.0)]))
    _check_spec(features, BATCH_SPEC)
    assert set(np.unique(features["bev"])) <= {0.0, 1.0}
    assert features["camera"].min() >= 0 and features["camera"].max() < len(CAMERA_PALETTE)
    assert F.features_from_snapshot(make_snapshot(history=3))["ego_status"].shape == BATCH_SPEC["ego_status"][0]


@pytest.mark.parametrize("base", [(0.0, 0.0, 0.0), (120.0, -40.0, 2.0)])
def test_object_ahead_is_first_agent_and_in_the_bev(base):
    snapshot = make_snapshot([(7, 30.0, -4.0, 0.0, 5.0), (3, 10.0, 0.0, 0.1, 8.0)], base=base)
    features = F.features_from_snapshot(snapshot)
    agents = features["agents"]
    x, y, c, s, vx, vy, length, width, valid = agents[0]
    assert (x, y) == pytest.approx((10.0, 0.0), abs=1e-4)
    assert (c, s) == pytest.approx((np.cos(0.1), np.sin(0.1)), abs=1e-5)
    assert (vx, vy) == pytest.approx((8 * np.cos(0.1), 8 * np.sin(0.1)), abs=1e-4)
    assert (length, width, valid) == pytest.approx((4.5, 2.0, 1.0))
    assert agents[1, :2] == pytest.approx((30.0, -4.0), abs=1e-4)
    assert np.all(agents[2:] == 0)
    bev = features["bev"]
    row, col = F.BEV_FRAME.pixel_of((10.0, 0.0))
    assert bev[CH["vehicles"], row, col] == 1
    assert bev[CH["vehicles"]][F.BEV_FRAME.pixel_of((10.0, 6.0))] == 0
    # 0.5 s ago the car (8 m/s) was 4 m behind, outside of its current box
    row_ago, col_ago = F.BEV_FRAME.pixel_of((10.0 - 4.0 * np.cos(0.1), -4.0 * np.sin(0.1)))
    assert bev[CH["vehicles_0.5s_ago"], row_ago, col_ago] == 1
    assert bev[CH["vehicles"], row_ago, col_ago] == 0
    # drivable and route under the ego, not 20 m to the right
    assert bev[CH["drivable"]][F.BEV_FRAME.pixel_of((0.0, 0.0))] == 1
    assert bev[CH["route"]][F.BEV_FRAME.pixel_of((5.0, 0.0))] == 1
    assert bev[CH["route"]][F.BEV_FRAME.pixel_of((5.0, 4.0))] == 0  # lane B is not on the route
    assert bev[CH["drivable"]][F.BEV_FRAME.pixel_of((5.0, -20.0))] == 0
    assert bev[CH["ego_past"]][F.BEV_FRAME.pixel_of((1.5, 0.0))] == 1
    assert bev[CH["ego_past"]][F.BEV_FRAME.pixel_of((-12.5, 0.0))] == 1  # 1.5 s ago at 10 m/s: centre at -13.5
    camera = features["camera"]
    assert camera[F.CAMERA_FRAME.pixel_of((10.0, 0.0))] == 4  # vehicle
    assert camera[F.CAMERA_FRAME.pixel_of((1.5, 0.0))] == 5  # ego
    assert camera[F.CAMERA_FRAME.pixel_of((20.0, -20.0))] == 0  # off-road


def test_left_is_positive_y_and_left_half_of_the_bev():
    features = F.features_from_snapshot(make_snapshot([(1, 12.0, 8.0, 0.0, 0.0)]))
    assert features["agents"][0, 1] == pytest.approx(8.0, abs=1e-4)
    vehicles = features["bev"][CH["vehicles"]]
    cols = np.flatnonzero(vehicles.any(axis=0))
    rows = np.flatnonzero(vehicles.any(axis=1))
    assert len(cols) and cols.max() < 64  # left half
    assert rows.max() < 128 - 16 / 0.5  # ahead of the rear axle: rows above the ego's
    # lane B (left of the ego) shows its solid left line at y = +6; lane A's dashed left line at y = +2
    solid, dashed = features["bev"][CH["solid_lines"]], features["bev"][CH["dashed_lines"]]
    row = F.BEV_FRAME.pixel_of((10.0, 0.0))[0]
    assert np.flatnonzero(dashed[row]).tolist() in ([59], [60])  # u = 64 - 2 / 0.5
    assert dashed[:, 64:].sum() == 0
    assert set(np.flatnonzero(solid[row]).tolist()) in ({51, 67}, {51, 68}, {52, 67}, {52, 68})  # y = +6, -2


def test_agents_sorted_by_distance_then_id_and_capped():
    rows = [(i, 5.0 + i, 0.0, 0.0, 0.0) for i in range(40, 0, -1)] + [(99, 0.0, 6.0, 0.0, 0.0), (98, 0.0, -6.0, 0, 0)]
    agents = F.features_from_snapshot(make_snapshot(rows))["agents"]
    assert agents[:, -1].sum() == MAX_AGENTS
    # ids 1, 98 and 99 are all 6 m away: by id
    assert np.allclose(agents[:4, :2], [(6.0, 0.0), (0.0, -6.0), (0.0, 6.0), (7.0, 0.0)])
    assert agents[-1, 0] == pytest.approx(5.0 + 28)  # 30 rows: ids 1..28 plus 98 and 99


def test_map_elements_route_first_and_inside_the_window():
    features = F.features_from_snapshot(make_snapshot())
    types = [MAP_TYPES[t] for t in features["map_types"][features["map_mask"]]]
    assert types[0] == "route"
    assert sorted(types) == sorted(["route", "centerline", "centerline", "solid_line", "solid_line",
                                    "dashed_line"])  # A's right + B's left solid, the shared line once
    points = features["map_points"][features["map_mask"]]
    x0, x1, y0, y1 = MAP_WINDOW
    assert points[..., 0].min() >= x0 - 1e-3 and points[..., 0].max() <= x1 + 1e-3
    assert points[0, 0] == pytest.approx((x0, 0.0), abs=1e-3) and points[0, -1] == pytest.approx((x1, 0.0), abs=1e-3)
    assert np.all(features["map_points"][~features["map_mask"]] == 0)


def test_ego_status_frames_and_command():
    status = F.features_from_snapshot(make_snapshot(command=Command.RIGHT))["ego_status"].reshape(4, 8)
    assert status[:, 0].tolist() == [100.0, 105.0, 110.0, 115.0]  # rows -16, -11, -6, -1 (velocity = 100 + row)
    assert status[:, 1] == pytest.approx([0.25] * 4) and np.allclose(status[:, 2:4], [0.5, -0.1])
    assert np.all(status[:, 4:] == np.eye(4)[int(Command.RIGHT)])
    short = F.ego_status(make_snapshot(history=7)).reshape(4, 8)
    assert short[:, 0].tolist() == [100.0, 100.0, 101.0, 106.0]  # padded with the oldest


def _future(speeds, headings=None, lateral=None):
    speeds = np.asarray(speeds, float)
    headings = np.zeros(8) if headings is None else np.asarray(headings, float)
    x = np.cumsum(speeds * 0.5)
    y = np.zeros(8) if lateral is None else np.asarray(lateral, float)
    return np.stack([x, y, headings], axis=-1)


def test_decisions_from_future():
    snapshot = make_snapshot()
    world_map, route = snapshot.map, snapshot.route
    pose = np.zeros(3)

    def decide(future, speed):
        lon, lat = F.decisions_from_future(future, speed, world_map, route, pose)
        return LONGITUDINAL[lon], LATERAL[lat]

    assert decide(_future([0.5] * 8), 1.0) == ("STOP", "STRAIGHT")
    assert decide(_future([10, 11, 12, 13, 14, 14, 15, 15]), 10.0) == ("ACCELERATE", "STRAIGHT")
    assert decide(_future([9, 8, 7, 6, 5, 4, 3, 3]), 10.0) == ("DECELERATE", "STRAIGHT")
    assert decide(_future([10] * 8), 10.0) == ("KEEP", "STRAIGHT")
    assert decide(_future([10] * 8, lateral=np.linspace(0.5, 4.0, 8)), 10.0) == ("KEEP", "LEFT_CHANGE")
    assert decide(_future([10] * 8, lateral=-np.linspace(0.5, 4.0, 8)), 10.0) == ("KEEP", "RIGHT_CHANGE")
    assert decide(_future([10] * 8, lateral=np.full(8, 1.5)), 10.0)[1] == "STRAIGHT"
    angle = np.linspace(np.pi / 16, np.pi / 2, 8)  # a 90-degree left turn on a 10 m radius
    left = np.stack([10 * np.sin(angle), 10 * (1 - np.cos(angle)), angle], axis=-1)
    assert decide(left, 5.0)[1] == "LEFT_TURN"
    right = left * np.array([1, -1, -1])
    assert decide(right, 5.0)[1] == "RIGHT_TURN"
    # an ego already 4 m left of the route (in lane B) that keeps its lane makes no lane change
    lon, lat = F.decisions_from_future(_future([10] * 8), 10.0, world_map, route, np.array([50.0, 4.0, 0.0]))
    assert LATERAL[lat] == "STRAIGHT"
    lon, lat = F.decisions_from_future(_future([10] * 8, lateral=-np.linspace(0.5, 4.0, 8)), 10.0, world_map, route,
                                       np.array([50.0, 4.0, 0.0]))
    assert LATERAL[lat] == "RIGHT_CHANGE"  # from B back into the route's lane A


def test_lane_changes_are_read_across_the_egos_lane_not_from_the_route():
    """A route whose lanes jump a lane to the left at x = 60 (as routes do before an exit): an ego that keeps
    lane A makes no lane change, though its offset from the route drops by 4 m; one that moves into B makes a
    left change, though its offset from the route ends where it began."""
    snapshot = make_snapshot()
    a, b = snapshot.map.lanes
    line = np.concatenate([a.centerline[a.centerline[:, 0] < 60], b.centerline[b.centerline[:, 0] >= 60]])
    route = Route(lane_ids=("A", "B"), centerline=line,
                  arc_length=np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))]))
    pose = np.array([40.0, 0.0, 0.0])
    for lateral, expected in ((None, "STRAIGHT"), (np.linspace(0.5, 4.0, 8), "LEFT_CHANGE")):
        lon, lat = F.decisions_from_future(_future([10] * 8, lateral=lateral), 10.0, snapshot.map, route, pose)
        assert LATERAL[lat] == expected
    plans = np.stack([_future([10] * 8), _future([10] * 8, lateral=np.linspace(0.5, 4.0, 8)),
                      _future([10] * 8, lateral=-np.linspace(0.5, 4.0, 8))])
    assert [LATERAL[i] for i in F.plan_decisions(plans, 10.0, snapshot.map, route, pose)[1]] == [
        "STRAIGHT", "LEFT_CHANGE", "RIGHT_CHANGE"]
    assert F.lane_shifts(snapshot.map, route, pose, plans[:, -1, :2]) == pytest.approx([0.0, 4.0, -4.0])


def test_prompt_round_trip():
    text = F.prompt_text(Command.LEFT, 23.6)
    assert text == "turn left at the next junction speed 24 m/s"
    tokens = F.tokenize(text)
    assert tokens.shape == (PROMPT_TOKENS,) and tokens.dtype == np.int64
    assert F.detokenize(tokens) == text and tokens[9:].tolist() == [0, 0, 0]
    assert F.PROMPT_VOCAB[0] == "<pad>" and len(set(F.PROMPT_VOCAB)) == len(F.PROMPT_VOCAB)
    assert F.prompt_text(Command.RIGHT, 80.0).endswith("speed 45 m/s")
    assert F.prompt_text(Command.UNKNOWN, -3.0) == "drive on speed 0 m/s"
    assert F.tokenize("follow the banana")[2] == F.PROMPT_VOCAB.index("<unk>")
    for command in Command:
        assert "<unk>" not in F.detokenize(F.tokenize(F.prompt_text(command, 12)))
    features = F.features_from_snapshot(make_snapshot())
    assert F.detokenize(features["prompt"]) == "follow the road speed 45 m/s"  # the ego's 115 m/s, clipped


def test_seg_future_and_target():
    snapshot = make_snapshot()
    base = np.zeros(3)
    future = F.seg_future(_objects([(1, 10.0, 0.0, 0.0, 0.0)], base), _objects([(1, 20.0, 8.0, 0.0, 0.0)], base),
                          snapshot.ego_pose)
    assert future.shape == (2, 32, 32) and future.dtype == np.uint8
    row, col = F.BEV_FRAME.pixel_of((10.0, 0.0))
    assert future[0, row // 4, col // 4] == 1 and future[1, row // 4, col // 4] == 0
    row, col = F.BEV_FRAME.pixel_of((20.0, 8.0))
    assert future[1, row // 4, col // 4] == 1
    bev = F.features_from_snapshot(snapshot)["bev"]
    target = F.seg_target(bev, future)
    assert target.shape == (len(SEG_CLASSES), 32, 32) and target.dtype == np.float32
    assert np.array_equal(target[0], bev[CH["drivable"]].reshape(32, 4, 32, 4).max(axis=(1, 3)))
    assert np.array_equal(target[3:], future)


def test_noise():
    objects = make_snapshot([(1, 10.0, 0.0, 0.0, 0.0), (2, 60.0, 0.0, 0.0, 0.0)]).objects
    pose = np.zeros(3)
    assert F.apply_noise(objects, pose, F.PerceptionNoise(), np.random.default_rng(0)) is objects
    assert len(F.apply_noise(objects, pose, F.PerceptionNoise(miss_probability=1.0), np.random.default_rng(0))) == 0
    kept = F.apply_noise(objects, pose, F.PerceptionNoise(range_limit=30.0), np.random.default_rng(0))
    assert kept.ids.tolist() == [1]
    noisy = F.PerceptionNoise(position_sigma=0.5, heading_sigma=0.05)
    one = F.apply_noise(objects, pose, noisy, np.random.default_rng(3))
    two = F.apply_noise(objects, pose, noisy, np.random.default_rng(3))
    assert np.array_equal(one.center, two.center) and not np.array_equal(one.center, objects.center)


# -- collection ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("diffvla")
    one = collect("navtest-mini", root / "w1", workers=1, limit=2)
    two = collect("navtest-mini", root / "w2", workers=2, limit=2)
    return one, two


def test_collect_is_byte_identical_for_any_worker_count(collected):
    one, two = collected
    names = sorted(p.name for p in one.iterdir())
    assert names == sorted(p.name for p in two.iterdir())
    assert "meta.json" in names and not any(name.endswith(".partial") for name in names)
    for name in names:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name


def test_dataset_reads_back_per_spec(collected):
    dataset = DiffVLADataset(collected[0])
    meta = json.loads((collected[0] / "meta.json").read_text())
    assert len(dataset) == meta["count"] == len(dataset.tokens) > 0
    assert set(dataset.scene_index.tolist()) == {0, 1}
    assert len(set(dataset.tokens)) == 2
    inputs, labels = dataset.batch(np.array([0, len(dataset) - 1, 3]))
    _check_spec(inputs, BATCH_SPEC, 3)
    _check_spec(labels, LABEL_SPEC, 3)
    assert set(np.unique(inputs["bev"])) <= {0.0, 1.0} and inputs["bev"].sum() > 0
    # the first sample is the snapshot at t = 0 of the first scene: the same features as built directly
    scene = split_scenes("navtest-mini")[0]
    direct = F.features_from_snapshot(World.build(scene.family, scene.seed).snapshot())
    first, first_labels = dataset.batch([0])
    for key in BATCH_SPEC:
        np.testing.assert_allclose(first[key][0], direct[key], atol=0.02, err_msg=key)  # map points are float16
    # the target starts near the ego and moves forward
    assert 0 < first_labels["target"][0, 0, 0] < first_labels["target"][0, -1, 0]


def test_truncated_or_missing_files_give_clear_errors(collected, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(collected[0], broken)
    bev = broken / "bev.npy"
    bev.write_bytes(bev.read_bytes()[:-1000])
    with pytest.raises(DatasetError, match="bev.npy"):
        DiffVLADataset(broken)
    shutil.copy(collected[0] / "bev.npy", bev)
    (broken / "camera.npy").unlink()
    with pytest.raises(DatasetError, match="camera.npy.*missing"):
        DiffVLADataset(broken)
    shutil.copy(collected[0] / "camera.npy", broken / "camera.npy")
    meta = json.loads((broken / "meta.json").read_text())
    (broken / "meta.json").write_text(json.dumps({**meta, "format_version": 999}))
    with pytest.raises(DatasetError, match="version"):
        DiffVLADataset(broken)
    (broken / "meta.json").unlink()
    with pytest.raises(DatasetError, match="meta.json"):
        DiffVLADataset(broken)
    assert set(FIELDS) <= {p.name[:-4] for p in broken.iterdir() if p.suffix == ".npy"}


def test_held_out_never_shares_a_scene(collected):
    dataset = DiffVLADataset(collected[0])
    train, val = dataset.held_out(fraction=0.5, seed=1)
    assert len(train) and len(val) and len(train) + len(val) == len(dataset)
    assert not set(dataset.scene_index[train].tolist()) & set(dataset.scene_index[val].tolist())
    again = dataset.held_out(fraction=0.5, seed=1)
    assert np.array_equal(again[1], val)


def test_training_samples_are_the_features_evaluation_computes():
    """The collected frames at t = 0 and t = 4 s equal the features of the evaluation cache's worlds there."""
    from simdrive.eval.cache import build_scene_cache
    from simdrive.eval.settings import EvalSettings

    scene = split_scenes("navtest-mini")[6]  # a dense highway: traffic beyond the simulated radius exists
    assert scene.family == "highway_dense"
    samples = collect_scene(scene)
    cache = build_scene_cache(scene, EvalSettings())
    for step in (0, 40):
        row = list(samples["step"]).index(step)
        evaluated = F.features_from_snapshot(cache.world(step).snapshot())
        for name in ("ego_status", "agents", "map_points", "map_types", "camera", "prompt"):
            stored = samples[name][row].astype(evaluated[name].dtype)
            np.testing.assert_allclose(stored, evaluated[name], atol=0.02 if name == "map_points" else 0,
                                       err_msg=f"{name} at step {step}")
        np.testing.assert_array_equal(np.unpackbits(samples["bev"][row], axis=-1), evaluated["bev"])


# -- recovery samples --------------------------------------------------------------------------------------
def _centre_distance(world_map, point) -> float:
    return min(float(shapely.distance(shapely.LineString(lane.centerline), shapely.points(point)))
               for lane in world_map.lanes)


def test_perturbed_states_lie_within_the_bounds_on_the_road_and_clear_of_traffic():
    scene = split_scenes("navtest-mini")[6]  # dense highway traffic
    world = World.from_scene(scene)
    for _ in range(20):
        world.step()
    recovery = Recovery()
    human = world.ego.state.copy()
    placed = [_perturbed_world(world, recovery, np.random.default_rng([7, k])) for k in range(30)]
    placed = [p for p in placed if p is not None]
    assert len(placed) >= 20
    np.testing.assert_array_equal(world.ego.state, human)  # the human's world is left as it was
    offsets = []
    for copy in placed:
        local = frames.to_local(copy.ego.state[:2], human[:3])
        offsets.append(local)
        assert abs(local[0]) <= recovery.longitudinal + 1e-6 and abs(local[1]) <= recovery.lateral + 1e-6
        assert abs(frames.wrap_angle(copy.ego.state[2] - human[2])) <= recovery.heading + 1e-9
        low, high = recovery.speed_scale
        assert low * human[3] - 1e-9 <= copy.ego.state[3] <= high * human[3] + 1e-9
        corners = frames.box_corners(frames.center_from_rear_axle(copy.ego.state[:2], copy.ego.state[2]),
                                       copy.ego.state[2], frames.EGO_LENGTH, frames.EGO_WIDTH)
        assert shapely.contains_xy(world.map.drivable_area, corners).all()
        boxes = shapely.polygons(world.objects().corners())
        assert not shapely.intersects(shapely.Polygon(corners), boxes).any()
    assert np.ptp(np.array(offsets)[:, 1]) > 2.0  # the draws spread across the lane, not one offset
    again = _perturbed_world(world, recovery, np.random.default_rng([7, 0]))
    np.testing.assert_array_equal(again.ego.state, placed[0].ego.state)  # seeded


def test_recovery_samples_are_labelled_by_pdm_closed_and_lead_back_to_a_lane_centre():
    scene = split_scenes("navtest-mini")[0]
    recovery = Recovery()
    human_only = collect_scene(scene)
    both = collect_scene(scene, recovery=recovery)
    n = len(human_only["step"])
    sources = both["source"]
    assert (sources[:n] == SOURCES.index("human")).all() and (sources[n:] == SOURCES.index("pdm_closed")).all()
    assert len(sources) - n >= 0.8 * (n * 5 // recovery.every)  # nearly every 1.5 s has one
    assert (both["step"][n:] % recovery.every == 0).all()
    for name in FIELDS:  # the human's samples are the same with or without the recovery ones
        np.testing.assert_array_equal(both[name][:n], human_only[name], err_msg=name)
    # each label is PDM-Closed's plan from its perturbed state: back within ~1 m (its +-1 m offsets) of a lane
    # centre after 4 s, however far from one the ego started
    world = World.from_scene(scene)
    checked = 0
    for row in range(n, len(sources)):
        step = int(both["step"][row])
        while world.step_count < step:
            world.step()
        placed = _perturbed_world(world, recovery, np.random.default_rng(
            [zlib.crc32(scene.token.encode()), step, 1]))
        plan = _teacher_plan(placed.snapshot())
        np.testing.assert_allclose(both["target"][row], plan, atol=1e-6)
        end = frames.to_world(plan[-1, :2], placed.ego.state[:3])
        assert _centre_distance(placed.map, end) < 1.2
        checked += 1
    assert checked >= 5


def test_collect_records_where_the_labels_come_from(collected, tmp_path):
    meta = json.loads((collected[0] / "meta.json").read_text())
    sources = meta["label_sources"]
    assert sources["human"]["samples"] + sources["pdm_closed"]["samples"] == meta["count"]
    assert sources["pdm_closed"]["samples"] > 0 and meta["recovery"]["teacher"] == "pdm_closed"
    dataset = DiffVLADataset(collected[0])
    assert int((np.asarray(dataset.arrays["source"]) == 1).sum()) == sources["pdm_closed"]["samples"]
    plain = json.loads((collect("navtest-mini", tmp_path / "plain", workers=1, limit=1, recovery=None)
                        / "meta.json").read_text())
    assert plain["recovery"] is None and plain["label_sources"]["pdm_closed"]["samples"] == 0
