"""`simdrive report RUN_DIR... --out DIR`: one static HTML page over evaluation runs.

    DIR/index.html     the page: no server and no network needed, open it from disk
    DIR/assets/        its charts (PNG, matplotlib) and animations (GIF, `simdrive.render`)

What it shows, top to bottom:
- the leaderboard of the runs (`report.leaderboard`) with a seeded bootstrap 95 % interval of each EPDMS
  over the scenes;
- EPDMS per scenario family, the nine sub-metrics of each stage, and the distribution of scene scores;
- per run, its worst scenes (lowest score first): the sub-metrics that fell short of 1 and their values,
  and animations of the frames that were scored, re-driven by the agent from the run's scene cache:
  stage one's `orig`, and the stage-two start point of the largest weight (the reason a scene's score
  is low is usually in one of the two). An agent that plans the same from the same observation (all the
  built-in ones) drives exactly the scored frames.

A small inline script marks the page when every image has loaded and records script errors (the browser
test reads both); the page works without it.
"""

from __future__ import annotations

import argparse
import html
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from .intervals import bootstrap_interval
from .leaderboard import leaderboard
from .tables import (
    SHORT_NAMES,
    STAGE_ONE_COLUMNS,
    STAGE_TWO_COLUMNS,
    PathLike,
    ReportError,
    family_frame,
    read_metadata,
    read_report,
    split_report,
)

WORST_SCENES = 3
FRAME_SIZE = (480, 300)
FRAME_FPS = 10

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border-bottom: 1px solid #ddd; padding: 4px 10px; text-align: right; }
th.text, td.text { text-align: left; }
img { max-width: 100%; }
.scene { border: 1px solid #ccc; border-radius: 6px; padding: 10px; margin: 12px 0; }
.frames { display: flex; gap: 12px; flex-wrap: wrap; }
.frames figure { margin: 0; }
.chip { display: inline-block; background: #fde2e2; color: #8a1010; border-radius: 4px; padding: 1px 6px;
        margin: 2px; font-size: 0.9em; }
.muted { color: #777; }
"""

# marks <body data-images-loaded="n/m" data-errors="..."> once every image has settled
CHECK_SCRIPT = """
window.simdriveErrors = [];
window.addEventListener('error', function (e) { window.simdriveErrors.push(String(e.message || e)); });
window.addEventListener('load', function () {
  var images = Array.prototype.slice.call(document.images);
  var loaded = images.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images-loaded', loaded + '/' + images.length);
  document.body.setAttribute('data-errors', window.simdriveErrors.join(' | '));
});
"""


class _Run:
    def __init__(self, path: Path):
        self.path = path
        self.meta = read_metadata(path)
        if not self.meta:
            raise ReportError(f"{path}: no metadata.json (not a run folder of `simdrive eval`)")
        self.scenes, self.summary = split_report(read_report(path / "report.csv"))
        self.agent = str(self.meta.get("agent", path.name))
        self.label = self.agent

    @property
    def scene_scores(self) -> np.ndarray:
        return self.scenes["score"].fillna(0.0).to_numpy(float)  # an invalid scene counts 0, as in EPDMS


def _labels(runs: list[_Run]) -> None:
    """Agents name the runs; where two runs share an agent, their split and protocol tell them apart."""
    for run in runs:
        if sum(other.agent == run.agent for other in runs) > 1:
            run.label = f"{run.agent} ({run.meta.get('split')}, {run.meta.get('protocol')})"


def _percent(value) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{100 * value:.1f}"


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], text_columns: int = 1) -> str:
    head = "".join(f"<th{' class=text' if i < text_columns else ''}>{html.escape(h)}</th>"
                   for i, h in enumerate(headers))
    body = "".join("<tr>" + "".join(f"<td{' class=text' if i < text_columns else ''}>{html.escape(str(c))}</td>"
                                    for i, c in enumerate(row)) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _leaderboard_section(runs: list[_Run]) -> str:
    board = leaderboard([run.path for run in runs], allow_mixed=True)  # each split / protocol ranked on its own
    by_key = {(r.agent, r.meta.get("split"), r.meta.get("protocol")): r for r in runs}
    rows = []
    for _, entry in board.iterrows():
        run = by_key[(entry["agent"], entry["split"], entry["protocol"])]
        low, high = bootstrap_interval(run.scene_scores)
        rows.append([entry["rank"], run.label, entry["split"], entry["protocol"],
                     _percent(entry["extended_pdm_score_combined"]), f"{_percent(low)} - {_percent(high)}",
                     _percent(entry["extended_pdm_score_stage_one"]), _percent(entry["extended_pdm_score_stage_two"]),
                     f"{entry['valid_scenes']} / {entry['scenes']}"])
    return ("<h2>Leaderboard</h2>" + _table(
        ["Rank", "Agent", "Split", "Protocol", "EPDMS", "95 % interval", "Stage one", "Stage two", "Valid scenes"],
        rows, text_columns=4) + "<p class=muted>The interval is a percentile bootstrap over scenes (2000 "
        "resamples, seed 0): how far the score could move on another draw of as many scenes.</p>")


def _save(figure, path: Path) -> str:
    figure.savefig(path, dpi=100, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(figure)
    return f"assets/{path.name}"


def _grouped_bars(axis, groups: list[str], series: dict[str, list[float]]) -> None:
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for index, (label, values) in enumerate(series.items()):
        axis.bar(x + (index - (len(series) - 1) / 2) * width, [100 * v for v in values], width, label=label)
    axis.set_xticks(x, groups)
    axis.set_ylim(0, 105)
    axis.grid(axis="y", alpha=0.3)


def _legend(figure, axis, count: int) -> None:
    """One legend above the plots, out of the bars' way."""
    handles, labels = axis.get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncols=min(count, 6), fontsize=9,
                  frameon=False)


def _charts(runs: list[_Run], assets: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = {run.label: family_frame(run.path / "report.csv").set_index("family") for run in runs}
    families = sorted({f for frame in frames.values() for f in frame.index if f != "all"})
    per_family = {label: [float(frame["score"].get(f, math.nan)) for f in families] for label, frame in frames.items()}
    figure, axis = plt.subplots(figsize=(11, 3.6))
    _grouped_bars(axis, families, per_family)
    axis.set_ylabel("EPDMS (%)")
    axis.set_title("EPDMS per scenario family")
    axis.tick_params(axis="x", labelrotation=20)
    _legend(figure, axis, len(runs))
    family_chart = _save(figure, assets / "families.png")

    figure, axes = plt.subplots(1, 2, figsize=(12, 3.6), sharey=True)
    for axis, columns, stage in ((axes[0], STAGE_ONE_COLUMNS, "stage one"), (axes[1], STAGE_TWO_COLUMNS, "stage two")):
        names = [SHORT_NAMES[c.rsplit("_stage_", 1)[0]] for c in columns]
        _grouped_bars(axis, names, {run.label: [float(run.summary["extended_pdm_score_combined"][c]) for c in columns]
                                    for run in runs})
        axis.set_title(f"Sub-metrics, {stage} (mean over valid scenes)")
    axes[0].set_ylabel("%")
    _legend(figure, axes[0], len(runs))
    metric_chart = _save(figure, assets / "metrics.png")

    figure, axis = plt.subplots(figsize=(11, 0.6 + 0.5 * len(runs)))
    scores = [100 * run.scene_scores for run in runs]
    axis.boxplot(scores, orientation="horizontal", widths=0.5, showfliers=False)
    rng = np.random.default_rng(0)  # jitter only
    for index, values in enumerate(scores, start=1):
        axis.scatter(values, index + rng.uniform(-0.18, 0.18, len(values)), s=9, alpha=0.6)
    axis.set_yticks(range(1, len(runs) + 1), [run.label for run in runs])
    axis.set_xlim(-2, 102)
    axis.set_xlabel("scene score (%), an invalid scene counts 0")
    axis.set_title("Distribution of scene scores")
    distribution_chart = _save(figure, assets / "scores.png")
    return ("<h2>Per family</h2>" f'<img src="{family_chart}" alt="EPDMS per scenario family">'
            "<h2>Sub-metrics</h2>" f'<img src="{metric_chart}" alt="sub-metrics of both stages">'
            "<h2>Scene scores</h2>" f'<img src="{distribution_chart}" alt="distribution of scene scores">')


def _shortfalls(row: pd.Series) -> list[str]:
    """'DAC 0.00 (stage one)' for each sub-metric below 1; the error of an invalid scene."""
    if not row["valid"]:
        return [f"invalid: {row.get('error', '')}"]
    found = []
    for columns, stage in ((STAGE_ONE_COLUMNS, "stage one"), (STAGE_TWO_COLUMNS, "stage two")):
        for column in columns:
            value = float(row[column])
            if not math.isnan(value) and value < 1.0 - 1e-9:
                found.append(f"{SHORT_NAMES[column.rsplit('_stage_', 1)[0]]} {value:.2f} ({stage})")
    return found


def _frames(run: _Run, token: str, agent, assets: Path) -> str:
    """The animations of the scene's scored frames: orig, and the heaviest stage-two start point."""
    from simdrive import metrics
    from simdrive.eval.cache import get_or_build
    from simdrive.eval.runner import safe_name
    from simdrive.eval.settings import EvalSettings
    from simdrive.render import record_frame, render_episode
    from simdrive.scenarios import scene as scene_ref

    settings = dict(run.meta.get("settings") or {})
    settings = EvalSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()
                               if k in EvalSettings.__dataclass_fields__})
    if settings.protocol != "two-stage":
        return "<p class=muted>(frames are drawn for the two-stage protocol only)</p>"
    ref = scene_ref(token)
    cache = get_or_build(Path(run.meta["cache"]), ref, settings)
    orig = record_frame(cache, agent, "orig")
    labels = [("orig", "stage one: orig (t = 0)", orig)]
    if cache.starts_now:
        anchor = orig.plans[0][-1] if settings.endpoint == "planned" else orig.ego.pose[-1]
        weights = metrics.stage_two_weights(anchor, [s.pose for s in cache.starts_now])
        best = int(np.argmax(weights))
        labels.append((f"now_{best}", f"stage two: now_{best} (t = 4 s, weight {weights[best]:.2f})",
                       record_frame(cache, agent, f"now_{best}")))
    figures = []
    for label, caption, episode in labels:
        name = f"{safe_name(run.label)}_{token}_{label}.gif"
        render_episode(episode, assets / name, fps=FRAME_FPS, size=FRAME_SIZE)
        failed = sorted({flag for index in range(len(episode)) for flag in episode.failed(index)})
        flags = "".join(f"<span class=chip>{html.escape(f)}</span>" for f in failed) or "<span class=muted>no flag"\
                "</span>"
        figures.append(f'<figure><img src="assets/{name}" alt="{html.escape(caption)}" width="{FRAME_SIZE[0]}">'
                       f"<figcaption>{html.escape(caption)}<br>{flags}</figcaption></figure>")
    return "<div class=frames>" + "".join(figures) + "</div>"


def _gallery(run: _Run, worst: int, assets: Path) -> str:
    from simdrive.agents import load_agent

    order = run.scenes.assign(counted=run.scene_scores).sort_values(["counted", "token"], kind="mergesort")
    agent = load_agent(run.agent) if worst else None
    cards = []
    for _, row in order.head(worst).iterrows():
        chips = "".join(f"<span class=chip>{html.escape(s)}</span>" for s in _shortfalls(row))
        cards.append(f"<div class=scene><h4>{html.escape(row['token'])}: score {_percent(row['counted'])} "
                     f"<span class=muted>({html.escape(str(row.get('scenario', '')))})</span></h4>"
                     f"<p>{chips or '<span class=muted>every sub-metric 1</span>'}</p>"
                     f"{_frames(run, row['token'], agent, assets) if row['valid'] else ''}</div>")
    return f"<h3>{html.escape(run.label)}</h3>" + "".join(cards)


def write_report(run_dirs: Sequence[PathLike], out: PathLike, worst: int = WORST_SCENES) -> Path:
    """Write DIR/index.html and DIR/assets/ for the runs; returns the page's path."""
    runs = [_Run(Path(path)) for path in run_dirs]
    if not runs:
        raise ReportError("no runs given")
    _labels(runs)
    out = Path(out)
    assets = out / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    splits = sorted({str(run.meta.get("split")) for run in runs})
    body = [f"<h1>simdrive report: {html.escape(', '.join(splits))}</h1>",
            f"<p class=muted>{len(runs)} run(s): {html.escape(', '.join(str(r.path) for r in runs))}</p>",
            _leaderboard_section(runs), _charts(runs, assets),
            f"<h2>Worst scenes</h2><p class=muted>Per run, the {worst} lowest-scoring scenes. Each animation is a "
            "scored 4 s frame: the agent's plan (cyan) executed (orange) among the reactive traffic, the human's "
            "drive in pink; the header lists the flags raised at each step.</p>"]
    body += [_gallery(run, worst, assets) for run in runs]
    page = (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>simdrive report</title>"
            f"<style>{STYLE}</style><script>{CHECK_SCRIPT}</script></head><body>{''.join(body)}</body></html>\n")
    path = out / "index.html"
    path.write_text(page, encoding="utf-8")
    return path


def report_main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="simdrive report", description="A static HTML page over evaluation runs: "
                                     "leaderboard with intervals, charts, and the worst scenes animated.")
    parser.add_argument("runs", nargs="+", help="run folders of `simdrive eval`")
    parser.add_argument("--out", required=True, help="output folder (index.html and assets/)")
    parser.add_argument("--worst", type=int, default=WORST_SCENES, help="worst scenes shown per run (default 3)")
    args = parser.parse_args(argv)
    try:
        path = write_report(args.runs, args.out, max(0, args.worst))
    except (ReportError, OSError) as error:
        print(f"simdrive report: error: {error}", file=sys.stderr)
        return 2
    print(path)
    return 0
