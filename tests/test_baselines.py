"""CI's score regression: re-evaluate navtest-mini with the baseline agents under both protocols (two-stage and
closed-loop-long) and compare with the committed leaderboard (`make baselines` regenerates it after an intended
change of scores)."""

import dataclasses
import json
import os
import warnings

from simdrive.eval.runner import build_cache, run_eval
from simdrive.eval.settings import EvalSettings
from simdrive.report.leaderboard import write_leaderboard
from simdrive.report.regress import regress_main
from simdrive.sensors.camera import available

BASELINE = os.path.join(os.path.dirname(__file__), "baselines", "navtest-mini.csv")
AGENTS = ("constant_velocity", "human", "pdm_closed", "ego_mlp", "diffvla", "diffvla_gt")  # as `make baselines`
SEQUENTIAL = ("constant_velocity", "human", "pdm_closed")  # re-run one frame at a time: the same bytes
TOLERANCE = "1e-4"  # identical code gives identical scores; this only absorbs float noise across machines
# The sensor diffvla sees camera images that Mesa's llvmpipe renders with the host's vector instructions: on another
# CPU a colour may round the other way and move a plan by a hair, enough to tip a frame's pass / fail sub-metric
# (one frame of navtest-mini moves a score by up to about 0.01). A broken perception costs tens of points.
RENDERED = ("diffvla",)
RENDERED_TOLERANCE = "0.02"


def test_navtest_mini_scores_match_the_committed_baselines(tmp_path, capsys):
    rendered, why = available()  # the sensor agent's rows need the cameras (EGL): checked where they render
    agents = AGENTS if rendered else tuple(agent for agent in AGENTS if agent not in RENDERED)
    if not rendered:
        warnings.warn(f"navtest-mini baselines: {', '.join(RENDERED)} not checked: {why}", stacklevel=1)
    settings = EvalSettings()
    build_cache("navtest-mini", settings, cache_root=str(tmp_path / "cache"), workers=2)
    runs = []
    closed_loop = dataclasses.replace(settings, protocol="closed-loop-long")
    for agent in agents:  # a two-stage and a closed-loop-long row each, as `make baselines`
        for protocol, out in ((settings, tmp_path / agent), (closed_loop, tmp_path / f"{agent}-closed-loop")):
            summary = run_eval(agent, "navtest-mini", protocol, out=out, workers=2, cache_root=str(tmp_path / "cache"))
            assert summary.invalid == 0
            runs.append(summary.out)
    for name, tolerance, kept in (("exact", TOLERANCE, lambda run: run.name.split("-")[0] not in RENDERED),
                                  ("rendered", RENDERED_TOLERANCE, lambda run: run.name.split("-")[0] in RENDERED)):
        if not any(kept(run) for run in runs):
            continue
        write_leaderboard([run for run in runs if kept(run)], str(tmp_path / name), allow_mixed=True)
        code = regress_main(["--baseline", BASELINE, "--candidate", str(tmp_path / f"{name}.csv"), "--only-candidate",
                             "--tolerance", tolerance])
        assert code == 0, capsys.readouterr().out
    # The batched frames (the default) against one world at a time: byte-identical reports, the same scene files
    # (but for their timings).
    sequential = dataclasses.replace(settings, frames="sequential")
    for agent in SEQUENTIAL:
        summary = run_eval(agent, "navtest-mini", sequential, out=tmp_path / f"{agent}-sequential", workers=2,
                           cache_root=str(tmp_path / "cache"))
        batched_run, sequential_run = tmp_path / agent, summary.out
        assert (sequential_run / "report.csv").read_bytes() == (batched_run / "report.csv").read_bytes(), agent
        scenes = sorted(path.name for path in (batched_run / "scenes").iterdir())
        assert scenes == sorted(path.name for path in (sequential_run / "scenes").iterdir())
        for name in scenes:
            assert _untimed(sequential_run / "scenes" / name) == _untimed(batched_run / "scenes" / name), name


def _untimed(path) -> dict:
    payload = json.loads(path.read_text())
    del payload["timing"]
    return payload
