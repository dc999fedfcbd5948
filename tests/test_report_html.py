"""`simdrive report`: the HTML page over runs (its tables, charts and animations of the scored frames), the
bootstrap intervals, `simdrive render --frame`, and the page in a real headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from simdrive.agents import load_agent
from simdrive.scenarios import split_scenes

from simdrive.eval.cache import build_scene_cache
from simdrive.eval.runner import run_eval
from simdrive.eval.settings import EvalSettings
from simdrive.render import record_frame, render_main
from simdrive.report.html import write_report
from simdrive.report.intervals import bootstrap_interval

SPLIT = """name = "tiny-report"
description = "two scenes"
[[scenes]]
family = "highway_sparse"
first_seed = 1000
count = 1
[[scenes]]
family = "roundabout"
first_seed = 1000
count = 1
"""
SETTINGS = EvalSettings(max_start_points=5)
AGENTS = ("constant_velocity", "human")


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    split = root / "tiny-report.toml"
    split.write_text(SPLIT)
    runs = []
    for agent in AGENTS:
        run_eval(agent, str(split), SETTINGS, out=root / agent, cache_root=str(root / "cache"), workers=2)
        runs.append(root / agent)
    return write_report(runs, root / "page", worst=1)


def _images(path: Path) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', path.read_text())


def test_the_page_has_the_leaderboard_with_intervals_and_every_asset(page):
    text = page.read_text()
    assert text.count("<table>") == 1 and "95 % interval" in text
    for agent in AGENTS:
        assert f"<td class=text>{agent}</td>" in text and f"<h3>{agent}</h3>" in text
    sources = _images(page)
    assert len(sources) == 3 + 2 * len(AGENTS)  # three charts; per run, the worst scene's orig and stage two
    for source in sources:
        assert (page.parent / source).is_file() and (page.parent / source).stat().st_size > 1000
    gifs = [page.parent / s for s in sources if s.endswith(".gif")]
    assert all(Image.open(gif).n_frames == 41 for gif in gifs)  # a scored frame: 4 s at 10 Hz, 41 states
    assert re.search(r"stage two: now_\d+ \(t = 4 s, weight 0\.\d\d\)", text)


def test_the_worst_scene_comes_first_with_its_shortfalls(page, tmp_path):
    import pandas as pd

    report = pd.read_csv(page.parent.parent / "constant_velocity" / "report.csv")
    scenes = report[~report["token"].str.startswith("extended_pdm_score")].sort_values(["score", "token"])
    worst = scenes.iloc[0]
    text = page.read_text()
    assert f"<h4>{worst['token']}: score {100 * worst['score']:.1f}" in text
    below = [c for c in scenes.columns if c.endswith("_stage_one") and worst[c] < 1.0]
    assert all(f"{worst[c]:.2f} (stage one)" in text for c in below)


def test_a_recorded_frame_is_the_scored_frame():
    """`record_frame` re-drives exactly what the protocol executes: the same plan from the same world."""
    from simdrive.eval.protocol import FRAME_STEPS, call_agent
    from simdrive.rollout import agent_observation

    scene = split_scenes("navtest-mini")[0]
    cache = build_scene_cache(scene, SETTINGS)
    agent = load_agent("constant_velocity")
    episode = record_frame(cache, agent, "now_1")
    world = cache.world(FRAME_STEPS)
    start = cache.starts_now[1]
    world.place_ego(start.pose, start.speed, start.acceleration)
    rollout = world.copy().rollout(call_agent(agent, agent_observation(world.snapshot(), agent), 0), FRAME_STEPS)
    assert len(episode) == FRAME_STEPS + 1
    np.testing.assert_allclose(episode.ego.pose, rollout.ego.pose)
    np.testing.assert_allclose(episode.ego.pose[0, :2], start.pose[:2])


def test_render_draws_a_two_stage_frame(tmp_path, capsys):
    out = tmp_path / "frame.gif"
    token = "highway_sparse-001000"
    assert render_main([token, "--agent", "constant_velocity", "--frame", "prev_0", "--out", str(out),
                        "--cache-dir", str(tmp_path / "cache"), "--size", "320x200"]) == 0
    assert Image.open(out).n_frames == 41
    assert render_main([token, "--agent", "constant_velocity", "--frame", "now_99", "--out", str(out),
                        "--cache-dir", str(tmp_path / "cache")]) == 2
    assert re.search(r"frame 'now_99': scene highway_sparse-001000 has \d+ stage-two start points",
                     capsys.readouterr().err)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=60))
def test_the_bootstrap_interval_holds_the_mean_and_is_deterministic(values):
    low, high = bootstrap_interval(values)
    mean = float(np.mean(values))
    assert low - 1e-12 <= mean <= high + 1e-12 and 0.0 <= low <= high <= 1.0
    assert bootstrap_interval(values) == (low, high)


def test_the_bootstrap_interval_narrows_with_more_scenes():
    rng = np.random.default_rng(1)
    few, many = rng.uniform(size=30), rng.uniform(size=300)
    width = [np.subtract(*bootstrap_interval(v)[::-1]) for v in (few, many)]
    assert width[1] < 0.5 * width[0]  # about 1/sqrt(10) as wide
    assert bootstrap_interval([0.7] * 10) == (0.7, 0.7)


def _chromium() -> str | None:
    return next((found for name in ("chromium", "chromium-browser", "google-chrome") if (found := shutil.which(name))),
                None)


@pytest.mark.skipif(_chromium() is None, reason="no Chromium on this machine (`.ci/run` installs Debian's `chromium` "
                    "with apt where it can)")
def test_the_page_renders_in_headless_chromium(page, tmp_path):
    browser = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
               "--allow-file-access-from-files", f"--user-data-dir={tmp_path / 'profile'}",
               "--virtual-time-budget=15000"]
    url = page.resolve().as_uri()
    dom = subprocess.run([*browser, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", dom.stdout).group(1)
    images = len(_images(page))
    assert f'data-images-loaded="{images}/{images}"' in body  # every chart and animation decoded
    assert 'data-errors=""' in body  # no script error
    assert "Uncaught" not in dom.stderr
    assert dom.stdout.count("<table>") == 1 and dom.stdout.count("<h3>") == len(AGENTS)
    shot = tmp_path / "page.png"
    subprocess.run([*browser, "--hide-scrollbars", "--window-size=1280,2400", f"--screenshot={shot}", url],
                   capture_output=True, timeout=120, check=True)
    image = Image.open(shot)
    assert image.size == (1280, 2400)
    assert len(np.unique(np.asarray(image.convert("L").resize((64, 120))))) > 20  # drawn, not a blank page
