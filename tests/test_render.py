"""simdrive.render: recorded episodes, their per-step flags, and the animations drawn from them."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from highway_env.vehicle.objects import Obstacle
from PIL import Image
from simdrive.agents.base import Agent
from simdrive.scenarios import scene

from simdrive import frames, render
from simdrive.types import PLAN_DT, PLAN_POSES, Trajectory
from simdrive.world import World

SCENE = "highway_sparse-001001"  # straight road, the ego at y = -4 heading +x, the lane ahead clear
OBSTACLE_ID = 999
OBSTACLE_AHEAD = 30.0  # [m] from the ego's box centre to the obstacle's
SIZE = (320, 200)


class SwerveLeft(Agent):
    """Keeps its speed and steers left by 3 m/s: off the road within about 2 s."""

    name = "swerve_left"
    inputs = frozenset({"ego_history"})

    def plan(self, observation):
        speed = float(observation["ego_history"][-1, 3])
        t = PLAN_DT * np.arange(1, PLAN_POSES + 1)
        return Trajectory(np.stack([speed * t, 3.0 * t, np.full(PLAN_POSES, np.arctan2(3.0, speed))], axis=1))


@pytest.fixture(scope="module")
def crash():
    """constant_velocity into a static obstacle placed in its lane 30 m ahead (3 s of driving)."""
    world = World.from_scene(scene(SCENE))
    pose = world.ego.state[:3]
    centre = frames.center_from_rear_axle(pose[:2], pose[2])
    obstacle = Obstacle(world.road, frames.points_to_hw(centre + OBSTACLE_AHEAD * np.array([1.0, 0.0])))
    obstacle.simdrive_id = OBSTACLE_ID
    world.road.objects.append(obstacle)
    return render.record_episode(SCENE, "constant_velocity", world=world, max_steps=30)


@pytest.fixture(scope="module")
def gif(crash, tmp_path_factory):
    path = render.render_episode(crash, tmp_path_factory.mktemp("render") / "crash.gif", fps=10, size=SIZE,
                                 view_m=80.0)
    with Image.open(path) as image:
        decoded = []
        for index in range(image.n_frames):
            image.seek(index)
            decoded.append(np.asarray(image.convert("RGB")).astype(int))
        duration = image.info.get("duration")
    return path, decoded, duration


def test_episode_records_every_step(crash):
    assert len(crash) == 31 and list(crash.steps) == list(range(31))
    assert len(crash.ego) == len(crash.objects) == len(crash.plans) == len(crash.human) == 31
    assert all(len(crash.flags[name]) == 31 for name in render.FLAG_NAMES)
    # a plan every 5 steps, held in between; in the world frame, straight ahead at the ego's speed
    assert list(crash.plan_steps) == [5 * (i // 5) for i in range(30)] + [25]
    pose, speed = crash.ego.pose[0], crash.ego.speed[0]
    expected = pose[:2] + speed * PLAN_DT * np.arange(1, PLAN_POSES + 1)[:, None] * [np.cos(pose[2]), np.sin(pose[2])]
    np.testing.assert_allclose(crash.plans[0][:, :2], expected, atol=1e-6)
    assert crash.plans[4] is crash.plans[0] and crash.plans[5] is not crash.plans[0]


def test_collision_flag_at_the_steps_the_boxes_overlap(crash):
    obstacle = [objects.corners()[list(objects.ids).index(OBSTACLE_ID)] for objects in crash.objects]
    overlap = [shapely.intersects(shapely.Polygon(e), shapely.Polygon(o))
               for e, o in zip(crash.ego.corners(), obstacle, strict=True)]
    flagged = crash.flags["collision"]
    assert flagged.any() and list(flagged) == overlap
    # physically: the front bumper reaches the obstacle's rear (30 - 2.5 - 1 m away) at about 26.5 m / v
    first = int(np.argmax(flagged))
    assert abs(first - 26.5 / crash.ego.speed[0] / 0.1) <= 1.0
    assert all(crash.collided_ids[i] == (OBSTACLE_ID,) for i in np.flatnonzero(flagged))
    assert not any(crash.collided_ids[i] for i in np.flatnonzero(~flagged))
    # TTC sees it coming: the 0.9 s projection fails in the steps before the contact, not at the start
    assert crash.flags["ttc"][first - 3:first].all() and not crash.flags["ttc"][0]
    assert not crash.flags["off_road"].any()


def test_off_road_plan_raises_off_road():
    episode = render.record_episode(SCENE, SwerveLeft(), max_steps=30)
    corners = episode.ego.corners()
    outside = ~shapely.contains_xy(episode.map.drivable_area, corners[..., 0], corners[..., 1]).all(axis=1)
    assert not outside[0] and outside[-1]
    assert list(episode.flags["off_road"]) == list(outside)
    assert episode.flags["wrong_way"][-1] and episode.flags["off_centerline"][-1]
    assert episode.failed(len(episode) - 1)[:2] == ["off_road", "wrong_way"]


def test_human_agent_raises_no_collision_or_off_road():
    episode = render.record_episode("highway_sparse-001000", "human", max_steps=60)
    assert not episode.flags["collision"].any()
    assert not episode.flags["off_road"].any()
    assert not episode.flags["wrong_way"].any()
    # the human agent replays the log it is drawn beside
    assert np.abs(episode.ego.pose[:, :2] - episode.human.pose[:, :2]).max() < 1.0


def test_gif_frames_count_size_and_timing(gif, crash):
    path, decoded, duration = gif
    assert path.exists() and path.suffix == ".gif"
    assert len(decoded) == len(crash)  # one frame per recorded state: steps + 1
    assert decoded[0].shape == (SIZE[1], SIZE[0], 3)
    assert duration == 100


def _near(pixels: np.ndarray, colour, tolerance: int = 24) -> np.ndarray:
    return (np.abs(pixels - np.array(colour)) <= tolerance).all(axis=-1)


def test_frames_are_drawn_and_follow_the_ego(gif):
    _, decoded, _ = gif
    header = render.HEADER_PX
    height, width = SIZE[1], SIZE[0]
    for frame in (decoded[0], decoded[-1]):  # the ego drove ~75 m: still at the view's centre
        colours = np.unique(frame.reshape(-1, 3), axis=0)
        assert len(colours) >= 8
        road = _near(frame, render.COLOURS["road"]) | _near(frame, render.COLOURS["route"], 6)
        assert road.mean() > 0.15
        assert _near(frame, render.COLOURS["background"]).mean() > 0.05
        centre = frame[header + (height - header) // 4: height - (height - header) // 4, width // 4: 3 * width // 4]
        assert _near(centre, render.COLOURS["ego"]).sum() >= 20
        assert _near(frame, render.COLOURS["plan"]).sum() >= 10
    assert _near(decoded[5], render.COLOURS["executed"]).sum() >= 10


def test_failed_flags_show_in_red(gif, crash):
    _, decoded, _ = gif
    first = int(np.argmax(crash.flags["collision"]))
    red = render.COLOURS["failed"]
    panel = render.HEADER_PX - 9  # the chips, above the timeline
    assert _near(decoded[0][:panel], red).sum() == 0
    assert _near(decoded[first][:panel], red).sum() > 100
    # the ring around the crashed ego
    assert _near(decoded[first][render.HEADER_PX:], red).sum() > _near(decoded[0][render.HEADER_PX:], red).sum()


def test_whole_map_view(crash):
    frame = next(render.render_frames(crash, size=SIZE, follow_ego=False, indices=[0]))
    pixels = np.asarray(frame).astype(int)
    assert frame.size == SIZE and _near(pixels, render.COLOURS["road"]).sum() > 100


def test_mp4_without_ffmpeg_falls_back_to_gif(crash, tmp_path, monkeypatch):
    monkeypatch.setattr(render.shutil, "which", lambda name: None)
    short = render.Episode(**{**crash.__dict__, "steps": crash.steps[:3], "objects": crash.objects[:3],
                              "plans": crash.plans[:3], "ego": crash.ego[:3], "human": crash.human[:3],
                              "plan_steps": crash.plan_steps[:3], "collided_ids": crash.collided_ids[:3],
                              "flags": {k: v[:3] for k, v in crash.flags.items()}})
    written = render.render_episode(short, tmp_path / "clip.mp4", size=(160, 120))
    assert written == tmp_path / "clip.gif" and written.exists()
    with Image.open(written) as image:
        assert image.n_frames == 3 and image.size == (160, 120)


@pytest.mark.skipif(render.shutil.which("ffmpeg") is None, reason="ffmpeg not installed")
def test_mp4_with_ffmpeg(crash, tmp_path):
    written = render.render_episode(crash, tmp_path / "clip.mp4", size=(161, 121))  # odd sizes are padded
    assert written == tmp_path / "clip.mp4" and written.stat().st_size > 1000


def test_render_main_writes_and_prints_the_path(tmp_path, capsys):
    out = tmp_path / "cli.gif"
    code = render.render_main(["highway_sparse-001000", "--agent", "constant_velocity", "--out", str(out),
                               "--steps", "4", "--size", "200x140", "--fps", "5"])
    assert code == 0 and out.exists()
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(out)
    with Image.open(out) as image:
        assert image.n_frames == 5 and image.info["duration"] == 200


def test_render_main_rejects_unknown_agent_and_scene(capsys):
    assert render.render_main(["highway_sparse-001000", "--agent", "no_such_agent"]) == 2
    assert render.render_main(["no_such_family-000001", "--agent", "human"]) == 2
    assert "error" in capsys.readouterr().err


def test_drives_exactly_as_run_closed_loop():
    from simdrive.agents import load_agent

    from simdrive.rollout import run_closed_loop

    episode = render.record_episode("highway_dense-001000", "constant_velocity")
    result = run_closed_loop(scene("highway_dense-001000"), load_agent("constant_velocity"))
    np.testing.assert_array_equal(episode.ego.pose, result.ego.pose)
    offroad = np.flatnonzero(episode.flags["off_road"])
    assert (offroad[0] if len(offroad) else None) == result.offroad_step
