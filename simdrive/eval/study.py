"""The pseudo-vs-closed study: does NAVSIM v2's two-stage pseudo-simulation EPDMS predict how an agent drives in
closed loop, and better than open-loop metrics do?

    simdrive study pseudo-vs-closed --split navtest --workers 2          # -> runs/study/navtest/

Cao et al. (2025), "Pseudo-Simulation for Autonomous Driving" (CoRL 2025, arXiv:2506.04218), report R^2 = 0.8
between pseudo-simulation EPDMS and closed-loop simulation, against 0.7 for the best open-loop metric. simdrive
can test that claim on the same scenes: each agent is evaluated with the `two-stage` protocol (the pseudo-simulation)
into `<out>/two-stage/<agent>` and with `closed-loop-long` (the agent drives ~16 s, replanning every 0.5 s) into
`<out>/closed-loop-long/<agent>`; both are ordinary resumable runs, so a rerun redoes nothing finished.

The analysis (`analyse`) reads the runs' scene files only: it can be rerun (`--analyse-only`), tested on hand-made
folders, and varied without rerunning anything (the sensitivity re-aggregates the two-stage score from each scene's
`detail`). Outputs in `<out>/`: agents.csv, correlations.csv, sensitivity.csv (+ .png), scatter-*.png,
engines.csv (with several `--engines`), summary.md and study.json; byte-stable for the same run folders.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simdrive.eval.runner import EvalSetupError, safe_name, write_report
from simdrive.metrics import combined_score, stage_two_weights
from simdrive.metrics.aggregate import SIGMA2

log = logging.getLogger(__name__)

# 12 agents across the quality range: the baselines, DiffVLA on ground truth and three variants, the human
# degraded four ways (its plans cost nothing, where PDM-Closed's degraded versions would cost as much as PDM-Closed
# four times over)
STUDY_AGENTS = ("constant_velocity", "ego_mlp", "human", "pdm_closed", "diffvla_gt", "diffvla_gt_no_vlm",
                "diffvla_gt_no_decel", "diffvla_gt_oracle", "human_noisy", "human_delayed", "human_slow",
                "human_left_bias")
PSEUDO, CLOSED = "two-stage", "closed-loop-long"
PREDICTORS = ("two_stage", "stage_one", "ade", "fde")  # the pseudo-simulation, then the open-loop metrics
TARGETS = ("closed_loop", "episode")  # the closed-loop score (mean window EPDMS), the nuPlan-like episode score
LEVELS = ("agents", "scenes")  # the agents' mean scores, or every (agent, scene) pair pooled
RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE = 1000, 0, 0.95
START_POINTS = (1, 2, 3, 5, 8, None)  # the first k stage-two pairs; None: all
SIGMA2S = (0.01, 0.1, 1.0, 10.0, math.inf)  # inf: uniform weights
ANCHORS = ("planned", "simulated")
REFERENCE = ('Cao et al. (2025), "Pseudo-Simulation for Autonomous Driving", CoRL 2025 (PMLR 305), '
             "arXiv:2506.04218")
REFERENCE_R2 = {"two_stage": 0.8, "open_loop": 0.7}  # pseudo-simulation EPDMS; the best open-loop metric
CORRELATION_COLUMNS = ("target", "predictor", "level", "n", "r2", "r2_low", "r2_high", "pearson", "pearson_low",
                       "pearson_high", "spearman", "spearman_low", "spearman_high")
NAMES = {"two_stage": "two-stage EPDMS", "stage_one": "stage-one EPDMS", "ade": "ADE [m]", "fde": "FDE [m]",
         "closed_loop": "closed-loop score", "episode": "episode score"}


class StudyError(EvalSetupError):
    """The study cannot be analysed or run (a run folder missing or malformed); the message names what."""


# ---- where the runs are -------------------------------------------------------------------------------------------

def default_out(split: str) -> Path:
    from simdrive.eval.runner import split_label

    return Path("runs") / "study" / safe_name(split_label(split))


def engine_folders(engines) -> list[str | None]:
    """One engine (or none: the run's default) keeps `<out>/<protocol>/<agent>`; several get a folder each."""
    return list(engines) if engines and len(engines) > 1 else [None]


def run_folder(out, protocol: str, agent: str, engine: str | None = None) -> Path:
    root = Path(out) / safe_name(engine) if engine else Path(out)
    return root / protocol / safe_name(agent)


# ---- reading the runs ---------------------------------------------------------------------------------------------

def read_run(run: Path) -> dict[str, dict]:
    """token -> scene payload (dropped ones included) of a run folder."""
    payloads = {}
    for path in sorted((run / "scenes").glob("*.json")):
        try:
            payload = json.loads(path.read_text())
            payloads[payload["token"]] = payload
        except (ValueError, KeyError, TypeError) as error:
            raise StudyError(f"{path}: not a scene result ({error})") from None
    if not payloads:
        raise StudyError(f"run folder {run} has no scene results in {run / 'scenes'}")
    return payloads


def _metadata(run: Path) -> dict:
    try:
        return json.loads((run / "metadata.json").read_text())
    except (OSError, ValueError):
        return {}


@dataclass
class Study:
    """Both protocols' payloads per (agent, scene), over the scenes every run has and none dropped."""

    agents: list[str]
    tokens: list[str]
    pseudo: list[list[dict]]  # [agent][scene]
    closed: list[list[dict]]
    endpoints: list[str]  # per agent: the stage-two anchor its two-stage run used (the default re-aggregation's)
    folders: list[tuple[Path, Path]]
    dropped: int  # scenes dropped at cache time (by any run)
    incomplete: int  # scenes some run lacks: left out (an unfinished run)


def load_study(out, agents, pseudo_engine: str | None = None, closed_engine: str | None = None) -> Study:
    folders = [(run_folder(out, PSEUDO, a, pseudo_engine), run_folder(out, CLOSED, a, closed_engine)) for a in agents]
    missing = [str(f) for pair in folders for f in pair if not (f / "scenes").is_dir()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise StudyError(f"missing run folder {missing[0]}{more}: run the study without --analyse-only, or give the "
                         "--agents, --out and --engines it ran with")
    runs = [(read_run(p), read_run(c)) for p, c in folders]
    every = [run for pair in runs for run in pair]
    dropped = {token for run in every for token, payload in run.items() if "dropped" in payload}
    union = set().union(*every) - dropped
    common = set.intersection(*(set(run) for run in every)) - dropped
    if union - common:
        log.warning("%d scenes are missing from some runs (an unfinished run?): analysed on the %d in all",
                    len(union - common), len(common))
    if not common:
        raise StudyError(f"no scene is in every run under {out}")
    tokens = sorted(common)
    return Study(list(agents), tokens, [[p[t] for t in tokens] for p, _ in runs],
                 [[c[t] for t in tokens] for _, c in runs],
                 [_metadata(p).get("settings", {}).get("endpoint", "planned") for p, _ in folders], folders,
                 len(dropped), len(union - common))


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):  # "" (none) or absent
        return math.nan


def _scene_value(payload: dict, name: str) -> float:
    """An invalid scene scores 0 under either protocol, as the runner counts it, and has no ADE / FDE."""
    extra, valid = payload.get("extra") or {}, bool(payload.get("valid"))
    if name in ("ade", "fde"):
        return _number(extra.get(name)) if valid else math.nan
    if not valid:
        return 0.0
    if name == "episode":
        return _number(extra.get("episode_score"))
    return _number(payload.get("stage_one_score" if name == "stage_one" else "score"))


def scene_values(study: Study) -> dict[str, np.ndarray]:
    """Predictor and target name -> an (agents, scenes) array."""
    values = {name: [[_scene_value(p, name) for p in row] for row in study.pseudo] for name in PREDICTORS}
    values.update({name: [[_scene_value(p, name) for p in row] for row in study.closed] for name in TARGETS})
    return {name: np.array(table, dtype=np.float64) for name, table in values.items()}


def _means(values: np.ndarray) -> np.ndarray:
    """Means over the last axis (scenes), NaN (no ADE) left out; an agent without any value gets NaN."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(values, axis=-1)


# ---- correlations -------------------------------------------------------------------------------------------------

def correlate(x, y) -> tuple[float, float, float]:
    """R^2 of the least-squares line (= Pearson^2), Pearson and Spearman over the pairs where both are finite;
    NaN with fewer than 3 pairs or a constant side (no line to fit, and scipy would warn)."""
    from scipy import stats

    x, y = np.asarray(x, dtype=np.float64).ravel(), np.asarray(y, dtype=np.float64).ravel()
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan, math.nan, math.nan
    pearson = float(stats.pearsonr(x, y).statistic)
    return pearson ** 2, pearson, float(stats.spearmanr(x, y).statistic)


def _pairs(x: np.ndarray, y: np.ndarray, level: str, scenes=None) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) points of a level from (agents, scenes) arrays, on the scenes `scenes` (a resample) if given."""
    if scenes is not None:
        x, y = x[:, scenes], y[:, scenes]
    return (_means(x), _means(y)) if level == "agents" else (x.ravel(), y.ravel())


def _count(x, y) -> int:
    return int(np.sum(np.isfinite(x) & np.isfinite(y)))


def bootstrap_indices(scenes: int, resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(resamples, scenes) scene indices drawn with replacement; every correlation uses the same draws."""
    return np.random.default_rng(seed).integers(0, scenes, size=(resamples, scenes))


def correlation_rows(values: dict[str, np.ndarray], resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED
                     ) -> list[dict]:
    """Every target x predictor x level with percentile bootstrap intervals over resampled scenes (at the agent
    level the agents' means are recomputed on each resample, so the interval says how the ranking could move on
    another draw of as many scenes)."""
    draws = bootstrap_indices(values["closed_loop"].shape[1], resamples, seed)
    tail = 100 * (1 - CONFIDENCE) / 2
    rows = []
    for target in TARGETS:
        for predictor in PREDICTORS:
            for level in LEVELS:
                x, y = _pairs(values[predictor], values[target], level)
                point = correlate(x, y)
                sampled = np.array([correlate(*_pairs(values[predictor], values[target], level, d)) for d in draws])
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # a statistic NaN on every resample
                    low, high = np.nanpercentile(sampled, [tail, 100 - tail], axis=0)
                row = {"target": target, "predictor": predictor, "level": level, "n": _count(x, y)}
                for index, name in enumerate(("r2", "pearson", "spearman")):
                    row.update({name: point[index], f"{name}_low": float(low[index]),
                                f"{name}_high": float(high[index])})
                rows.append(row)
    return rows


# ---- the sensitivity of the two-stage score to its aggregation ------------------------------------------------------

def _weights(anchor, xy, sigma2: float) -> np.ndarray:
    return np.full(len(xy), 1.0 / len(xy)) if math.isinf(sigma2) else stage_two_weights(anchor, xy, sigma2)


def reaggregate(payload: dict, k: int | None = None, sigma2: float = SIGMA2, anchor: str = "planned") -> float:
    """A two-stage scene's score from its `detail` with the first k start-point pairs (None: all), sigma^2 (inf:
    uniform weights) and the anchor given: the protocol's own aggregation (`combined_score` over
    `stage_two_weights`), so the default settings give the scene's `score` back and nothing is rerun."""
    if not payload.get("valid"):
        return 0.0
    detail = payload.get("detail")
    if not detail:
        raise StudyError(f"scene {payload.get('token')}: no `detail` to re-aggregate (a two-stage run from before "
                         "the study; rerun it)")
    s1, now, prev = detail["stage_one"], detail["stage_two"]["now"], detail["stage_two"]["prev"]
    if not now["xy"]:
        return float(payload["stage_one_score"])
    n = len(now["xy"]) if k is None else min(k, len(now["xy"]))
    anchors = detail["anchors"][anchor]
    return combined_score(float(s1["orig"]), now["score"][:n], _weights(anchors["orig"], now["xy"][:n], sigma2),
                          float(s1["prev"]), prev["score"][:n], _weights(anchors["prev"], prev["xy"][:n], sigma2))


def has_detail(study: Study) -> bool:
    return all(p.get("detail") for row in study.pseudo for p in row if p.get("valid"))


def reaggregation_error(study: Study) -> float:
    """The largest |default re-aggregation - score| over the valid two-stage scenes: 0 up to rounding when `detail`
    is what the protocol aggregated (the sensitivity is only worth reading then)."""
    errors = [abs(reaggregate(p, anchor=endpoint) - float(p["score"]))
              for row, endpoint in zip(study.pseudo, study.endpoints, strict=True) for p in row if p.get("valid")]
    return max(errors, default=0.0)


def _variants(endpoints: list[str]) -> list[tuple[str, str, dict, bool]]:
    """(setting, value label, reaggregate keywords, whether it is the runs' default), one setting varied at a time."""
    found = [("start_points", "all" if k is None else str(k), {"k": k}, k is None) for k in START_POINTS]
    found += [("sigma2", "uniform" if math.isinf(s) else f"{s:g}", {"sigma2": s}, s == SIGMA2) for s in SIGMA2S]
    return found + [("anchor", a, {"anchor": a}, set(endpoints) == {a}) for a in ANCHORS]


def sensitivity_rows(study: Study, closed: np.ndarray) -> list[dict]:
    rows = []
    for setting, label, change, default in _variants(study.endpoints):
        two_stage = np.array([[reaggregate(p, **{"anchor": endpoint, **change}) for p in row]
                              for row, endpoint in zip(study.pseudo, study.endpoints, strict=True)])
        row = {"setting": setting, "value": label, "default": default, "two_stage": float(two_stage.mean())}
        for level in LEVELS:
            r2, pearson, spearman = correlate(*_pairs(two_stage, closed, level))
            row.update({f"{level}_r2": r2, f"{level}_pearson": pearson, f"{level}_spearman": spearman})
        rows.append(row)
    return rows


# ---- cost ---------------------------------------------------------------------------------------------------------

def _seconds(payloads: list[dict]) -> float:
    """The scenes' own timings (cache + evaluation): read from the files, so the same on every analysis."""
    found = [_number((p.get("timing") or {}).get(key)) for p in payloads for key in ("cache_s", "evaluate_s")]
    return float(sum(value for value in found if math.isfinite(value)))


def _plans(payloads: list[dict], protocol: str) -> int | None:
    """Planner calls over the valid scenes: two-stage 2 stage-one frames + 2 per start-point pair; closed-loop-long
    its `plans`; None where a scene does not say."""
    total = 0
    for p in payloads:
        if not p.get("valid"):
            continue
        if protocol == PSEUDO:
            if not p.get("detail"):
                return None
            total += 2 + 2 * len(p["detail"]["stage_two"]["now"]["xy"])
        else:
            plans = _number((p.get("extra") or {}).get("plans"))
            if not math.isfinite(plans):
                return None
            total += int(plans)
    return total


def agent_rows(study: Study, values: dict[str, np.ndarray]) -> list[dict]:
    rows = []
    for index, agent in enumerate(study.agents):
        pseudo, closed = study.pseudo[index], study.closed[index]
        row = {"agent": agent, "scenes": len(study.tokens),
               "two_stage_valid": sum(bool(p.get("valid")) for p in pseudo),
               "closed_loop_valid": sum(bool(p.get("valid")) for p in closed)}
        row.update({name: float(_means(values[name][index])) for name in (*PREDICTORS, *TARGETS)})
        for name, payloads, protocol in (("two_stage", pseudo, PSEUDO), ("closed_loop", closed, CLOSED)):
            plans = _plans(payloads, protocol)
            row[f"{name}_plans"] = "" if plans is None else plans
            row[f"{name}_seconds"] = round(_seconds(payloads), 3)
        rows.append(row)
    return rows


def window_rows(study: Study) -> list[dict]:
    """Per agent and 4 s window of the long drive: the mean window score over the valid scenes that reached it,
    beside the two-stage stage score it mirrors (window 0 starts where stage one does; the later ones are the
    states the agent reached itself, which stage two imitates)."""
    rows = []
    for agent, pseudo, closed in zip(study.agents, study.pseudo, study.closed, strict=True):
        windows: dict[int, list[float]] = {}
        for payload in closed:
            for index, window in enumerate((payload.get("detail") or {}).get("windows", [])):
                windows.setdefault(index, []).append(float(window["score"]))
        stage = {0: [_number(p.get("stage_one_score")) for p in pseudo if p.get("valid")],
                 1: [_number(p.get("stage_two_score")) for p in pseudo if p.get("valid")]}
        for index in sorted(windows):
            mirror = [value for value in stage[min(index, 1)] if math.isfinite(value)]
            rows.append({"agent": agent, "window": index, "start_s": 4.0 * index, "scenes": len(windows[index]),
                         "score": float(np.mean(windows[index])),
                         "two_stage_mirror": float(np.mean(mirror)) if mirror else math.nan})
    return rows


def window_plot(path: Path, rows: list[dict]) -> str:
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7.5, 4.8))
    axis = figure.subplots()
    for index, agent in enumerate(dict.fromkeys(row["agent"] for row in rows)):
        chosen = [row for row in rows if row["agent"] == agent]
        axis.plot([row["start_s"] + 2.0 for row in chosen], [row["score"] for row in chosen], marker="o", label=agent,
                  color=colormaps["tab20"](index % 20))
    axis.set(xlabel="window centre [s] of the closed-loop drive", ylabel="mean window EPDMS", ylim=(0, 1.02),
             title="How the closed-loop score evolves over the drive")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=6, ncol=2)
    return _save(figure, path)


# ---- plots --------------------------------------------------------------------------------------------------------

def _save(figure, path: Path) -> str:
    figure.tight_layout()
    figure.savefig(path, dpi=100, metadata={"Software": None})  # no version stamp: the same inputs, the same bytes
    return path.name


def _line(axis, x, y) -> None:
    keep = np.isfinite(x) & np.isfinite(y)
    if math.isfinite(correlate(x, y)[0]):
        slope, intercept = np.polyfit(x[keep], y[keep], 1)
        ends = np.array([x[keep].min(), x[keep].max()])
        axis.plot(ends, slope * ends + intercept, color="black", linewidth=1)


def scatter(path: Path, x, y, predictor: str, level: str, agents: list[str], target: str = "closed_loop") -> str:
    """Agent level: one labelled point per agent; scene level: every (agent, scene) pair, coloured by agent."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6.4, 4.8))
    axis = figure.subplots()
    if level == "agents":
        axis.scatter(x, y, s=18)
        for name, px, py in zip(agents, x, y, strict=True):
            if math.isfinite(px) and math.isfinite(py):
                axis.annotate(name, (px, py), fontsize=6, xytext=(3, 2), textcoords="offset points")
    else:
        colours = np.repeat(np.arange(len(agents)) % 20, len(x) // max(1, len(agents)))
        axis.scatter(x, y, s=6, alpha=0.4, c=colours, cmap="tab20", vmin=0, vmax=19, linewidths=0)
    _line(axis, x, y)
    r2 = correlate(x, y)[0]
    axis.set(xlabel=NAMES[predictor], ylabel=NAMES[target],
             title=f"{NAMES[predictor]} vs {NAMES[target]} ({level}): R² = {r2:.3f}, n = {_count(x, y)}")
    axis.title.set_fontsize(9)
    axis.grid(alpha=0.3)
    return _save(figure, path)


def sensitivity_plot(path: Path, rows: list[dict]) -> str:
    from matplotlib.figure import Figure

    settings = list(dict.fromkeys(row["setting"] for row in rows))
    figure = Figure(figsize=(11, 3.4))
    for axis, setting in zip(figure.subplots(1, len(settings), sharey=True), settings, strict=True):
        chosen = [row for row in rows if row["setting"] == setting]
        for level in LEVELS:
            axis.plot(range(len(chosen)), [row[f"{level}_r2"] for row in chosen], marker="o", label=level)
        axis.set_xticks(range(len(chosen)), [row["value"] for row in chosen])
        axis.set(title=setting, ylim=(0, 1.05), xlim=(-0.5, len(chosen) - 0.5))
        axis.grid(alpha=0.3)
    figure.axes[0].set_ylabel("R² with the closed-loop score")
    figure.axes[0].legend(fontsize=8)
    return _save(figure, path)


# ---- summary ------------------------------------------------------------------------------------------------------

def _f(value, digits: int = 3) -> str:
    return "n/a" if value == "" or value is None or not math.isfinite(float(value)) else f"{float(value):.{digits}f}"


def _table(headers: list[str], rows: list[list]) -> list[str]:
    from simdrive.report.tables import markdown_table

    return [markdown_table(headers, rows).rstrip("\n"), ""]


def _interval(row: dict, name: str) -> str:
    return f"{_f(row[name])} [{_f(row[name + '_low'])}, {_f(row[name + '_high'])}]"


def summary_text(info: dict, agents: list[dict], correlations: list[dict], sensitivity: list[dict] | None,
                 engines: list[dict] | None, plots: list[str], windows: list[dict] = ()) -> str:
    lines = [f"# Pseudo-simulation vs closed loop on {info['split']}", "",
             f"{len(agents)} agents on {info['scenes']} scenes (each under both protocols; {info['dropped_scenes']} "
             f"dropped at cache time, {info['incomplete_scenes']} missing from some run, left out). Two-stage: "
             f"NAVSIM v2's pseudo-simulation; closed-loop-long: the agent drives the scene, scored over 4 s windows. "
             f"Intervals: 95 % percentile bootstrap over scenes ({info['bootstrap']['resamples']} resamples, seed "
             f"{info['bootstrap']['seed']}).", "", "## Agents", ""]
    lines += _table(["agent", "two-stage EPDMS", "stage-one EPDMS", "ADE [m]", "FDE [m]", "closed-loop", "episode",
                     "valid (two-stage / closed)"],
                    [[r["agent"], _f(r["two_stage"]), _f(r["stage_one"]), _f(r["ade"], 2), _f(r["fde"], 2),
                      _f(r["closed_loop"]), _f(r["episode"]), f"{r['two_stage_valid']} / {r['closed_loop_valid']}"]
                     for r in agents])
    for target in TARGETS:
        lines += [f"## Correlation with the {NAMES[target]}", ""]
        lines += _table(["predictor", "level", "n", "R²", "Pearson", "Spearman", "NAVSIM v2's R²"],
                        [[NAMES[r["predictor"]], r["level"], r["n"], _interval(r, "r2"), _interval(r, "pearson"),
                          _interval(r, "spearman"),
                          ("0.8 (pseudo-simulation)" if r["predictor"] == "two_stage" else "0.7 (best open-loop)")
                          if target == "closed_loop" and r["level"] == "agents" else ""]
                         for r in correlations if r["target"] == target])
    lines += [f"NAVSIM v2's values: {REFERENCE}: pseudo-simulation EPDMS correlates with closed-loop simulation at "
              "R² = 0.8, the best open-loop metric at R² = 0.7; their points are planners, so the agent-level rows "
              "are the ones to compare (with far fewer agents here, hence the wide intervals). ADE / FDE are "
              "lower-is-better: their Pearson and Spearman are negative when they predict well.", ""]
    lines += ["## Sensitivity of the two-stage score to its aggregation", ""]
    if sensitivity is None:
        lines += ["Not computed: the two-stage runs' scenes have no `detail` (runs from before the study).", ""]
    else:
        error = info["reaggregation_max_error"]
        lines += [f"Re-aggregated from each scene's `detail`, one setting varied at a time (default marked *); the "
                  f"default reproduces every scene's score to {error:.1e}"
                  + ("" if error <= 1e-9 else " (MORE than 1e-9: the detail is not what was scored; distrust this)")
                  + ". Correlations with the closed-loop score.", ""]
        lines += _table(["setting", "value", "two-stage EPDMS", "R² agents", "Pearson agents", "Spearman agents",
                         "R² scenes", "Pearson scenes", "Spearman scenes"],
                        [[r["setting"], r["value"] + (" *" if r["default"] else ""), _f(r["two_stage"]),
                          *(_f(r[f"{level}_{name}"]) for level in LEVELS for name in ("r2", "pearson", "spearman"))]
                         for r in sensitivity])
    if engines:
        lines += ["## Traffic engines", "", "Two-stage EPDMS on one engine against the closed-loop score on another.",
                  ""]
        lines += _table(["pseudo engine", "closed engine", "level", "n", "R²", "Pearson", "Spearman"],
                        [[r["pseudo_engine"], r["closed_engine"], r["level"], r["n"], _f(r["r2"]), _f(r["pearson"]),
                          _f(r["spearman"])] for r in engines])
    if windows:
        count = max(row["window"] for row in windows) + 1
        lines += ["## The closed-loop score per 4 s window", "",
                  "Mean window EPDMS over the scenes that reached the window; in brackets the two-stage score it "
                  "mirrors (window 0: stage one; the later ones: stage two).", ""]
        by_agent = {}
        for row in windows:
            by_agent.setdefault(row["agent"], {})[row["window"]] = row
        lines += _table(["agent", *(f"{4 * i}-{4 * i + 4} s" for i in range(count))],
                        [[agent, *(f"{_f(cells[i]['score'])} ({_f(cells[i]['two_stage_mirror'])})" if i in cells
                                   else "" for i in range(count))] for agent, cells in by_agent.items()])
    seconds, plans = info["seconds"], info["planner_calls"]
    lines += ["## Cost", "", "Summed over the scenes' own timings (cache + evaluation; a run over several workers "
              "takes less wall time); planner calls over the valid scenes (two-stage: 2 + 2 per start-point pair).",
              ""]
    lines += _table(["protocol", "scene seconds", "planner calls"],
                    [[protocol, f"{seconds[protocol]:.1f}", "unknown" if plans[protocol] is None else plans[protocol]]
                     for protocol in (PSEUDO, CLOSED)])
    lines += ["## Plots", "", *(f"- `{name}`" for name in plots), ""]
    return "\n".join(lines)


# ---- the analysis -------------------------------------------------------------------------------------------------

@dataclass
class StudyReport:
    out: Path
    scenes: int
    agents: list[str]
    correlations: list[dict]


def engine_rows(crossed: dict[tuple[str, str], Study]) -> list[dict]:
    """Two-stage EPDMS on engine A against the closed-loop score on engine B, for every pair (A = B included)."""
    rows = []
    for (pseudo, closed), study in crossed.items():
        values = scene_values(study)
        for level in LEVELS:
            x, y = _pairs(values["two_stage"], values["closed_loop"], level)
            r2, pearson, spearman = correlate(x, y)
            rows.append({"pseudo_engine": pseudo, "closed_engine": closed, "level": level, "n": _count(x, y),
                         "r2": r2, "pearson": pearson, "spearman": spearman})
    return rows


def analyse(out, agents=STUDY_AGENTS, engines=None, split: str | None = None, resamples: int | None = None,
            seed: int = BOOTSTRAP_SEED) -> StudyReport:
    """Every output of the study from the run folders under `out` alone (refuses, naming it, if one is missing,
    before writing anything). With several engines the main outputs are the first engine's, and engines.csv
    crosses them all."""
    out, agents, resamples = Path(out), list(agents), RESAMPLES if resamples is None else resamples
    primary = engine_folders(engines)[0]
    crossed = {(a, b): load_study(out, agents, a, b) for a in engines for b in engines} if primary else {}
    study = crossed[primary, primary] if primary else load_study(out, agents)
    values = scene_values(study)
    agents_table = agent_rows(study, values)
    write_report(agents_table, out / "agents.csv")
    correlations = correlation_rows(values, resamples, seed)
    write_report(correlations, out / "correlations.csv")
    plots = [scatter(out / f"scatter-{predictor}-{level}.png", *_pairs(values[predictor], values["closed_loop"], level),
                     predictor, level, agents) for predictor in PREDICTORS for level in LEVELS]
    windows = window_rows(study)
    if windows:
        write_report(windows, out / "windows.csv")
        plots.append(window_plot(out / "windows.png", windows))
    sensitivity, error = None, None
    if has_detail(study):
        error = reaggregation_error(study)
        if error > 1e-9:
            log.warning("the default re-aggregation is %.1e off the scenes' scores: the sensitivity is not trustworthy",
                        error)
        sensitivity = sensitivity_rows(study, values["closed_loop"])
        write_report(sensitivity, out / "sensitivity.csv")
        plots.append(sensitivity_plot(out / "sensitivity.png", sensitivity))
    else:
        log.warning("the two-stage runs have no per-scene `detail`: no sensitivity (rerun them)")
    engines_table = engine_rows(crossed) if crossed else None
    if engines_table:
        write_report(engines_table, out / "engines.csv")
    first_pseudo, first_closed = study.folders[0]
    seconds = {PSEUDO: sum(r["two_stage_seconds"] for r in agents_table),
               CLOSED: sum(r["closed_loop_seconds"] for r in agents_table)}
    plans = {protocol: None if any(r[f"{name}_plans"] == "" for r in agents_table)
             else sum(r[f"{name}_plans"] for r in agents_table)
             for protocol, name in ((PSEUDO, "two_stage"), (CLOSED, "closed_loop"))}
    info = {
        "split": split or _metadata(first_pseudo).get("split", ""), "agents": agents, "engines": list(engines or []),
        "protocols": [PSEUDO, CLOSED],
        "runs": {agent: [str(p.relative_to(out)), str(c.relative_to(out))] for agent, (p, c) in
                 zip(agents, study.folders, strict=True)},
        "scenes": len(study.tokens), "dropped_scenes": study.dropped, "incomplete_scenes": study.incomplete,
        "settings": {PSEUDO: _metadata(first_pseudo).get("settings"), CLOSED: _metadata(first_closed).get("settings")},
        "bootstrap": {"resamples": resamples, "seed": seed, "confidence": CONFIDENCE,
                      "method": "percentile; scenes resampled with replacement, agent means recomputed"},
        "sensitivity": {"start_points": ["all" if k is None else k for k in START_POINTS],
                        "sigma2": ["uniform" if math.isinf(s) else s for s in SIGMA2S], "anchors": list(ANCHORS),
                        "default": {"start_points": "all", "sigma2": SIGMA2, "anchor": sorted(set(study.endpoints))}},
        "reaggregation_max_error": error,
        "seconds": {key: round(value, 3) for key, value in {**seconds, "total": sum(seconds.values())}.items()},
        "planner_calls": plans, "reference": {"paper": REFERENCE, "r2": REFERENCE_R2},
    }
    (out / "study.json").write_text(json.dumps(info, indent=1) + "\n")
    (out / "summary.md").write_text(summary_text(info, agents_table, correlations, sensitivity, engines_table, plots,
                                                 windows))
    return StudyReport(out, len(study.tokens), agents, correlations)


# ---- launching the runs -------------------------------------------------------------------------------------------

def _protocol_settings(base, protocol: str, traffic: str | None):
    try:
        return dataclasses.replace(base, protocol=protocol, traffic=traffic)
    except ValueError as error:  # e.g. a simdrive without the closed-loop-long protocol
        raise StudyError(f"protocol {protocol!r}: {error}") from None


def run_study(split: str = "navtest", agents=STUDY_AGENTS, out=None, workers: int = 1, backend: str = "local",
              ray_address: str | None = None, cache_root: str = "cache", tokens=None, families=None,
              limit: int | None = None, engines=None, settings=None, resamples: int | None = None,
              seed: int = BOOTSTRAP_SEED) -> StudyReport:
    """Run every agent under both protocols (per engine if several), resumable: a rerun redoes nothing finished;
    then `analyse`. One line per finished run."""
    from simdrive.eval.runner import run_eval, split_label
    from simdrive.eval.settings import EvalSettings

    out, base, started = Path(out or default_out(split)), settings or EvalSettings(), time.time()
    several = len(engine_folders(engines)) > 1
    for engine in engines or [None]:
        chosen = {protocol: _protocol_settings(base, protocol, engine or base.traffic) for protocol in (PSEUDO, CLOSED)}
        for agent in agents:
            for protocol in (PSEUDO, CLOSED):
                run = run_folder(out, protocol, agent, engine if several else None)
                done = run_eval(agent, split, chosen[protocol], out=run, workers=workers, backend=backend,
                                resume=True, cache_root=cache_root, ray_address=ray_address, tokens=tokens,
                                families=families, limit=limit)
                print(f"{protocol:<16} {agent:<22} score {done.combined:.4f} over {done.evaluated} scenes "
                      f"({done.invalid} invalid, {done.dropped} dropped) in {done.seconds:.1f} s -> {run}", flush=True)
                if done.internal:
                    log.warning("%s: %d scenes failed inside simdrive (first: %s)", run, done.internal,
                                done.first_internal_error)
    report = analyse(out, agents, engines, split_label(split), resamples, seed)
    log.info("study of %d agents on %d scenes in %.0f s -> %s", len(agents), report.scenes, time.time() - started, out)
    return report
