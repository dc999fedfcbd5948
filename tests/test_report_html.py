"""`simdrive report`: the HTML page over runs (its tables, charts, animations of the scored frames of the scored
agent, the scene browser), the bootstrap intervals, `simdrive render --frame`, and the page in a real headless
Chromium driven over its DevTools pipe (filters that hide rows, scenes that open on their frames)."""

from __future__ import annotations

import json
import math
import os
import re
import select
import shlex
import shutil
import subprocess
import time
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from simdrive.agents import load_agent
from simdrive.scenarios import scene as scene_ref
from simdrive.scenarios import split_scenes

import simdrive.sensors
from simdrive.eval.cache import build_scene_cache, get_or_build
from simdrive.eval.runner import run_eval
from simdrive.eval.settings import EvalSettings
from simdrive.render import record_frame, render_episode, render_main
from simdrive.report import html as report_html
from simdrive.report.html import FRAME_FPS, FRAME_SIZE, report_main, write_report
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
# label -> (agent, arguments): a sweep of one agent (its default, and scale=0.4), beside another agent
RUNS = {"constant_velocity": ("constant_velocity", {}), "human_slow": ("human_slow", {}),
        "human_slow@scale=0.4": ("human_slow", {"scale": 0.4})}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("report")
    split = root / "tiny-report.toml"
    split.write_text(SPLIT)
    found = {}
    for label, (agent, arguments) in RUNS.items():
        out = root / label.replace("@", "-").replace("=", "-")
        run_eval(agent, str(split), SETTINGS, out=out, cache_root=str(root / "cache"), workers=2, agent_args=arguments)
        found[label] = out
    return found


@pytest.fixture(scope="module")
def page(runs) -> Path:
    return write_report(list(runs.values()), next(iter(runs.values())).parent / "page", worst=1)


def _images(path: Path) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', path.read_text())


def _scene_tokens(run: Path) -> pd.DataFrame:
    report = pd.read_csv(run / "report.csv")
    return report[~report["token"].str.startswith("extended_pdm_score")]


class _Rows(HTMLParser):
    """The scene browser's rows: each <details class=scene-row>'s attributes and the text of its body."""

    def __init__(self):
        super().__init__()
        self.rows: list[dict] = []
        self.depth = 0

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if tag == "details" and "scene-row" in (attributes.get("class") or ""):
            self.rows.append({**attributes, "text": "", "images": []})
            self.depth = 1
        elif tag == "details" and self.depth:
            self.depth += 1
        elif tag == "img" and self.depth:
            self.rows[-1]["images"].append(attributes["src"])

    def handle_endtag(self, tag):
        if tag == "details" and self.depth:
            self.depth -= 1

    def handle_data(self, data):
        if self.depth:
            self.rows[-1]["text"] += data


def _browser_rows(page: Path) -> list[dict]:
    parser = _Rows()
    parser.feed(page.read_text())
    return parser.rows


def test_the_page_has_the_leaderboard_with_intervals_and_every_asset(page):
    text = page.read_text()
    assert text.count("<table>") == 1 and "95 % interval" in text  # the leaderboard (forensics tables aside)
    for label in RUNS:
        assert f"<td class=text>{label}</td>" in text and f"<h3>{label}</h3>" in text
    sources = set(_images(page))
    gifs = {s for s in sources if s.endswith(".gif")}
    cameras = {s for s in sources if s.endswith("_cam_f0.png")}
    assert len(sources - gifs - cameras) == 3  # the three charts
    if simdrive.sensors.available()[0]:  # each drawn frame has its start's front camera beside it
        assert cameras == {gif.removesuffix(".gif") + "_cam_f0.png" for gif in gifs}
        assert all(Image.open(page.parent / c).size == report_html.CAMERA_SIZE for c in cameras)
    assert gifs == {f"assets/{p.name}" for p in (page.parent / "assets").glob("*.gif")}  # all shown, none left over
    for source in sources:
        assert (page.parent / source).is_file() and (page.parent / source).stat().st_size > 1000
    assert all(Image.open(page.parent / gif).n_frames == 41 for gif in gifs)  # a scored frame: 4 s at 10 Hz
    for index in range(len(RUNS)):  # each run's worst scene: orig and its heaviest stage-two start point at least
        drawn = [re.search(r"_(orig|prev|now)(_\d+)?\.gif$", g).group(1) for g in gifs
                 if g.startswith(f"assets/{index}-")]
        assert {"orig", "now"} <= set(drawn)
    assert re.search(r"stage two: now_\d+ \(t = 4 s, weight 0\.\d\d among the now frames\)", text)


def test_the_worst_scene_comes_first_with_its_shortfalls(page, runs):
    scenes = _scene_tokens(runs["constant_velocity"]).sort_values(["score", "token"])
    worst = scenes.iloc[0]
    text = page.read_text()
    assert f"<h4>{worst['token']}: score {100 * worst['score']:.1f}" in text
    below = [c for c in scenes.columns if c.endswith("_stage_one") and worst[c] < 1.0]
    assert all(f"{worst[c]:.2f} (stage one)" in text for c in below)


def _rendered(run: Path, token: str, agent, label: str, out: Path) -> bytes:
    meta = json.loads((run / "metadata.json").read_text())
    cache = get_or_build(Path(meta["cache"]), scene_ref(token), SETTINGS)
    return render_episode(record_frame(cache, agent, label), out, fps=FRAME_FPS, size=FRAME_SIZE).read_bytes()


def test_each_run_of_a_sweep_is_animated_by_its_own_agent(page, runs, tmp_path):
    """Two runs of `human_slow`, with its default and with scale=0.4: both ranked, each one's animation is of
    its own arguments' agent (drawn again here, byte for byte), not of the other's."""
    text = page.read_text()
    assert "<td class=text>human_slow</td>" in text and "<td class=text>human_slow@scale=0.4</td>" in text
    agents = {"1-human_slow": load_agent("human_slow"), "2-human_slow-scale-0.4": load_agent("human_slow", scale=0.4)}
    for slug, run in zip(agents, (runs["human_slow"], runs["human_slow@scale=0.4"]), strict=True):
        (shown,) = (page.parent / "assets").glob(f"{slug}_*_orig.gif")  # the run's worst scene
        token = shown.name.removeprefix(f"{slug}_").removesuffix("_orig.gif")
        drawn = {other: _rendered(run, token, agent, "orig", tmp_path / f"{other}.gif")
                 for other, agent in agents.items()}
        assert drawn[slug] != next(gif for other, gif in drawn.items() if other != slug)  # the arguments matter here
        assert shown.read_bytes() == drawn[slug]


@pytest.fixture(scope="module")
def altered(runs, tmp_path_factory):
    """Copies of the human_slow run that cannot be animated as scored: one whose recorded agent code differs from
    today's (its identity's agent_tree), one whose arguments the agent does not take; the first with a scene's
    forensics written in and another's left out (a result from before forensics)."""
    root = tmp_path_factory.mktemp("altered")
    changed, unbuildable = root / "changed", root / "unbuildable"
    for copy in (changed, unbuildable):
        shutil.copytree(runs["human_slow"], copy)
    meta = json.loads((changed / "metadata.json").read_text())
    meta["identity"]["agent_tree"]["digest"] = "0123456789abcdef"
    (changed / "metadata.json").write_text(json.dumps(meta))
    meta = json.loads((unbuildable / "metadata.json").read_text())
    meta["agent_args"] = {"no_such_argument": 1}
    (unbuildable / "metadata.json").write_text(json.dumps(meta))
    first, second = sorted((changed / "scenes").glob("*.json"))
    payload = json.loads(first.read_text())
    progress = {"stage": "stage_one", "metric": "ego_progress", "step": None, "time": None, "object": None}
    payload["forensics"] = [{"stage": "stage_one", "frame": "orig", "metric": "no_at_fault_collisions", "value": 0.0,
                             "step": 17, "time": 1.7, "object": "7", "detail": "hit the rear of vehicle 7"},
                            {**progress, "frame": "prev", "value": 0.9, "detail": "progress 90 %"},
                            {**progress, "frame": "orig", "value": 0.8, "detail": "progress 80 %"}]
    first.write_text(json.dumps(payload))
    payload = json.loads(second.read_text())
    payload.pop("forensics", None)
    second.write_text(json.dumps(payload))
    return root, [changed, unbuildable], first.stem, second.stem


def test_a_run_whose_agent_is_not_the_scored_one_is_refused_not_animated(altered, capsys):
    root, runs, _, _ = altered
    page = write_report(runs, root / "page", worst=2)
    text = page.read_text()
    assert not list((root / "page" / "assets").glob("*.gif"))  # nothing animated by another agent
    changed = ("No frames drawn: the code of agent human_slow differs from the scored one (agent_tree "
               "0123456789abcdef scored, ")
    unbuildable = ("No frames drawn: agent human_slow@no_such_argument=1 cannot be constructed with the run&#x27;s "
                   "arguments {&#x27;no_such_argument&#x27;: 1}: TypeError")
    assert changed in text and unbuildable in text
    assert "<td class=text>human_slow@no_such_argument=1</td>" in text  # the run is still ranked, by its label
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 2  # once per run, not per scene
    assert warnings[0].startswith(f"simdrive report: warning: {runs[0]}: no frames drawn: the code of agent "
                                  "human_slow differs")


def test_a_scene_shows_its_forensics_or_says_it_has_none(altered):
    root, runs, with_forensics, without = altered
    rows = {row["id"]: row for row in _browser_rows(write_report(runs[:1], root / "forensics", worst=0))}
    text = rows[f"scene-0-{with_forensics}"]["text"]
    # one line per stage and metric, then every check (the tables' cells run together in the text)
    assert ("stage oneNCorig0.00orig: t = 1.7 s (step 17)7hit the rear of vehicle 7"
            "stage oneEPprev, orig0.80orig: --progress 80 %") in text  # NC first (the metrics' order), EP's lowest
    assert f"3 failed checks in all, each told by simdrive explain {runs[0]} {with_forensics}" in text
    assert "written before scene forensics existed" in rows[f"scene-0-{without}"]["text"]


def test_the_browser_lists_every_scene_of_every_run(page, runs):
    rows = _browser_rows(page)
    assert len(rows) == sum(len(_scene_tokens(run)) for run in runs.values())
    for index, (label, run) in enumerate(runs.items()):
        report = _scene_tokens(run).set_index("token")
        worst = report.sort_values(["score"]).index[0]
        for token, scene in report.iterrows():
            (row,) = [r for r in rows if r["id"] == f"scene-{index}-{token}"]
            payload = json.loads((run / "scenes" / f"{token}.json").read_text())
            assert (row["data-family"], row["data-agent"]) == (scene["scenario"], label)
            assert float(row["data-epdms"]) == pytest.approx(scene["score"], abs=1e-6)
            assert float(row["data-stage-one"]) == pytest.approx(payload["stage_one_score"], abs=1e-6)
            assert float(row["data-stage-two"]) == pytest.approx(payload["stage_two_score"], abs=1e-6)
            failed = {report_html.SHORT_NAMES[c.rsplit("_stage_", 1)[0]] for c in report.columns
                      if "_stage_" in c and scene[c] < 1.0}
            assert set(row["data-failed"].split()) == failed
            if token == worst:  # drawn: its frames open in the row
                assert row["images"] and "To draw them" not in row["text"]
            else:
                assert not row["images"]
                command = re.search(r"To draw them, run from the folder this report was made in:(.+)$",
                                    row["text"]).group(1)
                assert shlex.split(command)[-2:] == ["--scenes", token] and "--worst 1" in command


def test_the_printed_command_draws_the_scene(page, runs, tmp_path):
    """The command a not-drawn scene shows, run (into another folder), draws that scene's frames."""
    (row,) = [r for r in _browser_rows(page) if r["id"].startswith("scene-0-") and not r["images"]]
    words = shlex.split(re.search(r"made in:(.+)$", row["text"]).group(1))
    words[words.index("--out") + 1] = str(tmp_path / "again")
    assert words[:2] == ["simdrive", "report"] and report_main(words[2:]) == 0
    (again,) = [r for r in _browser_rows(tmp_path / "again" / "index.html") if r["id"] == row["id"]]
    assert again["images"] and all((tmp_path / "again" / source).is_file() for source in again["images"])


def test_an_unknown_scene_is_one_clear_error(runs, tmp_path, capsys):
    assert report_main([str(runs["human_slow"]), "--out", str(tmp_path / "page"), "--scenes", "merge-009999"]) == 2
    assert capsys.readouterr().err.strip() == ("simdrive report: error: --scenes: scene 'merge-009999' is in none "
                                              "of the runs")


def test_zero_bars_are_marked_and_intervals_drawn():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots()
    report_html._grouped_bars(axis, ["a", "b", "c"], {"one": [0.0, 0.5, math.nan]},
                              {"one": ([math.nan, 0.4, math.nan], [math.nan, 0.65, math.nan])})
    assert [t.get_text() for t in axis.texts] == ["0"]  # the zero bar's value, nothing for the others
    (stroke,) = [line for line in axis.get_lines() if len(line.get_xdata()) == 2 and line.get_linewidth() == 3]
    assert list(stroke.get_ydata()) == [0, 0] and np.ptp(stroke.get_xdata()) == pytest.approx(0.8)
    (bars,) = axis.collections  # one error bar: the family with an interval
    (segment,) = bars.get_segments()
    assert segment[:, 1].tolist() == pytest.approx([40.0, 65.0])
    plt.close(figure)


def test_family_labels_do_not_collide():
    """Twenty long family names side by side: the labels are parallel (one angle), so they stay apart when the
    distance across two neighbours, the tick spacing times the sine of the angle, is at least a label's height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"intersection_unprotected_hard_{i}" for i in range(20)]
    figure = report_html._family_figure(names, {"a": [0.5] * 20, "b": [0.7] * 20}, {})
    figure.canvas.draw()
    labels = figure.axes[0].get_xticklabels()
    (angle,) = {label.get_rotation() for label in labels}
    ticks = figure.axes[0].transData.transform([(0, 0), (1, 0)])
    label = figure.text(0, 0, names[0], fontsize=labels[0].get_fontsize())  # the same text, unrotated
    height = label.get_window_extent(figure.canvas.get_renderer()).height
    assert 0 < angle < 90 and (ticks[1, 0] - ticks[0, 0]) * math.sin(math.radians(angle)) > 1.2 * height
    plt.close(figure)


def test_a_recorded_frame_is_the_scored_frame():
    """`record_frame` re-drives exactly what the protocol executes: the same plan from the same world."""
    from simdrive.eval.execute import FRAME_STEPS, call_agent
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


def _chromium_binary() -> str | None:
    return next((found for name in ("chromium", "chromium-browser", "google-chrome") if (found := shutil.which(name))),
                None)


class Chromium:
    """Headless Chromium driven over its DevTools pipe (`--remote-debugging-pipe`: JSON messages, NUL-terminated,
    read on the browser's fd 3 and written on its fd 4), so a test can use the page as a person does, without
    a driver library. `open(url)` loads a page; `js(expression)` evaluates in it; `screenshot(path)`."""

    def __init__(self, profile: Path, size: tuple[int, int] = (1280, 900)):
        commands, self._to_browser = os.pipe()
        self._from_browser, replies = os.pipe()

        def pipes_on_3_and_4():
            duplicated = os.dup(commands), os.dup(replies)  # above 4, so that neither is overwritten below
            os.dup2(duplicated[0], 3)
            os.dup2(duplicated[1], 4)

        self.process = subprocess.Popen(
            [_chromium_binary(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--hide-scrollbars", "--allow-file-access-from-files", "--remote-debugging-pipe",
             f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}", "about:blank"],
            close_fds=False, preexec_fn=pipes_on_3_and_4, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(commands)
        os.close(replies)
        self._buffer, self._id, self.events = b"", 0, []
        target = self._send("Target.createTarget", url="about:blank")["targetId"]
        self._session = self._send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        self._send("Page.enable", session=True)
        self._send("Emulation.setDeviceMetricsOverride", session=True, width=size[0], height=size[1],
                   deviceScaleFactor=1, mobile=False)

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            if not select.select([self._from_browser], [], [], max(0.0, deadline - time.monotonic()))[0]:
                raise TimeoutError("Chromium did not answer in time")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed its DevTools pipe")
            self._buffer += chunk
        message, _, self._buffer = self._buffer.partition(b"\0")
        return json.loads(message)

    def _send(self, method: str, session: bool = False, timeout: float = 60.0, **params) -> dict:
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if session:
            message["sessionId"] = self._session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            self.events.append(reply)

    def open(self, url: str, timeout: float = 60.0) -> None:
        """Load `url` and wait for its load event (every image settled)."""
        for address in ("about:blank", url):  # by way of a blank page: a new hash alone would not load anew
            self.events.clear()
            self._send("Page.navigate", session=True, url=address)
            deadline = time.monotonic() + timeout
            while not any(event.get("method") == "Page.loadEventFired" for event in self.events):
                self.events.append(self._read(deadline))

    def js(self, expression: str):
        result = self._send("Runtime.evaluate", session=True, expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path, clip: dict | None = None) -> Path:
        import base64

        extra = {"clip": {**clip, "scale": 1}} if clip else {}
        data = self._send("Page.captureScreenshot", session=True, format="png", captureBeyondViewport=bool(clip),
                          **extra)
        path.write_bytes(base64.b64decode(data["data"]))
        return path

    def close(self) -> None:
        try:
            self._send("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        os.close(self._to_browser)
        os.close(self._from_browser)


needs_chromium = pytest.mark.skipif(_chromium_binary() is None, reason="no Chromium on this machine (`.ci/run` "
                                    "installs Debian's `chromium` with apt where it can)")

VISIBLE_ROWS = ("Array.from(document.querySelectorAll('details.scene-row'))"
                ".filter(r => r.checkVisibility()).map(r => r.id)")


def _choose(filter_key: str, value: str) -> str:
    """JavaScript that picks `value` in the browser's filter `filter_key` as a person does (a change event)."""
    return (f"(() => {{ const s = document.querySelector('select.scene-filter[data-key={filter_key}]'); "
            f"s.value = {json.dumps(value)}; s.dispatchEvent(new Event('change')); return s.value; }})()")


@pytest.fixture(scope="module")
def chromium(tmp_path_factory):
    browser = Chromium(tmp_path_factory.mktemp("chromium"))
    yield browser
    browser.close()


@needs_chromium
def test_the_page_renders_in_headless_chromium(page, chromium, tmp_path):
    chromium.open(page.resolve().as_uri())
    images = len(_images(page))
    assert chromium.js("document.body.getAttribute('data-images-loaded')") == f"{images}/{images}"  # all decoded
    assert chromium.js("document.body.getAttribute('data-errors')") == ""  # no script error
    assert chromium.js("document.querySelectorAll('table:not(.forensics)').length") == 1  # the leaderboard
    assert chromium.js("document.querySelectorAll('h3').length") == len(RUNS)
    shot = Image.open(chromium.screenshot(tmp_path / "page.png"))
    assert shot.size == (1280, 900)
    assert len(np.unique(np.asarray(shot.convert("L").resize((64, 45))))) > 20  # drawn, not a blank page


@needs_chromium
def test_the_browser_filters_rows_and_opens_a_scene_on_its_frames(page, runs, chromium):
    url = page.resolve().as_uri()
    chromium.open(url)
    every = [row["id"] for row in _browser_rows(page)]
    assert chromium.js(VISIBLE_ROWS) == every  # nothing filtered yet
    chromium.js(_choose("family", "roundabout"))
    roundabout = [row["id"] for row in _browser_rows(page) if row["data-family"] == "roundabout"]
    assert chromium.js(VISIBLE_ROWS) == roundabout and len(roundabout) == len(RUNS)
    chromium.js(_choose("agent", "human_slow@scale=0.4"))
    (only,) = chromium.js(VISIBLE_ROWS)
    assert only == "scene-2-roundabout-001000"
    assert chromium.js("document.getElementById('scene-count').textContent") == f"1 of {len(every)} scenes shown"
    chromium.js(_choose("agent", ""))
    chromium.js(_choose("family", ""))
    failing = next(row for row in _browser_rows(page) if row["data-failed"])
    metric = failing["data-failed"].split()[0]
    chromium.js(_choose("failed", metric))
    assert chromium.js(VISIBLE_ROWS) == [row["id"] for row in _browser_rows(page)
                                         if metric in row["data-failed"].split()]
    # open a drawn scene by clicking its row: its animations show, decoded; the address keeps the view
    drawn = next(row for row in _browser_rows(page) if row["images"] and metric in row["data-failed"].split())
    frames = f"Array.from(document.getElementById('{drawn['id']}').querySelectorAll('.frames img'))"
    assert chromium.js(f"{frames}.every(i => !i.checkVisibility())")  # closed: hidden
    chromium.js(f"document.getElementById('{drawn['id']}').querySelector('summary').click()")
    shown = chromium.js(f"{frames}.map(i => i.checkVisibility() && i.getBoundingClientRect().height > 100 "
                        "&& i.naturalWidth)")
    assert shown == [FRAME_SIZE[0]] * len(drawn["images"])
    hash_ = chromium.js("location.hash")
    assert f"failed={metric}" in hash_ and f"scene={drawn['id']}" in hash_
    chromium.open(url + hash_)  # a link to the view opens it again
    assert chromium.js(f"document.getElementById('{drawn['id']}').open") is True
    assert chromium.js(VISIBLE_ROWS) == [row["id"] for row in _browser_rows(page)
                                         if metric in row["data-failed"].split()]
    chromium.js("document.querySelector('button[data-sort=epdms]').click()")  # worst first
    order = chromium.js(VISIBLE_ROWS)
    scores = {row["id"]: float(row["data-epdms"]) for row in _browser_rows(page)}
    assert [scores[i] for i in order] == sorted(scores[i] for i in order)
