"""The leaderboard: several evaluation runs merged into one ranked table (CSV and Markdown).

One row per agent x split x protocol (x human filter), the agent named with its arguments
(``pdm_closed@target_speed=25``: ``simdrive.agents.agent_label``, so a sweep's runs rank side by side): the combined
EPDMS, the stage-one and stage-two scores, the 18 sub-metric means and the valid / total scene counts, read from
each run's ``report.csv`` summary rows and ``metadata.json``, then the 95 % bootstrap interval of each of the three
scores over the run's scenes. Rows are ranked by EPDMS; runs of other splits, protocols, human-filter settings or
scene sets are refused unless ``allow_mixed`` (``--allow-mixed``), which ranks each split x protocol x filter apart.

``paired_comparison(run_a, run_b)`` is the paired difference A - B of every score and sub-metric over the scenes
both runs scored, with its paired bootstrap interval. ``simdrive leaderboard RUN... [--out PREFIX]`` and
``simdrive leaderboard --compare RUN_A RUN_B [--out PREFIX]`` are :func:`leaderboard_main`.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from simdrive.agents.registry import agent_label
from simdrive.metrics import COMBINED_TOKEN, METRIC_NAMES, STAGE_ONE_TOKEN, STAGE_TWO_TOKEN

from .intervals import NOTE, mean_interval, paired_difference
from .tables import (
    METRIC_LABELS,
    SHORT_NAMES,
    SUB_METRIC_COLUMNS,
    PathLike,
    ReportError,
    markdown_table,
    parse_bool,
    percent,
    read_metadata,
    read_report,
    scene_frame,
    scene_stage_scores,
    split_report,
    with_interval,
)

KEY_COLUMNS = ("agent", "split", "protocol", "human_filter")
SCORE_COLUMNS = (COMBINED_TOKEN, STAGE_ONE_TOKEN, STAGE_TWO_TOKEN)
VALUE_COLUMNS = (*SCORE_COLUMNS, *SUB_METRIC_COLUMNS)  # all in [0, 1] (or NaN)
COUNT_COLUMNS = ("valid_scenes", "scenes")
# appended after the columns `regress` compares, which it reads by name and keeps reading without these
INTERVAL_COLUMNS = tuple(f"{column}_{end}" for column in SCORE_COLUMNS for end in ("low", "high"))
# closed-loop-long runs only (empty for the others): the episode summary's means over the scenes (an invalid
# scene counts 0 in the episode score and route completion, and as collided), each with its interval
EPISODE_VALUES = ("episode_score", "route_completion", "at_fault_collision_rate")
EPISODE_COLUMNS = tuple(f"{column}{end}" for column in EPISODE_VALUES for end in ("", "_low", "_high"))
LEADERBOARD_COLUMNS = ("rank", "split", "agent", "protocol", "human_filter", *VALUE_COLUMNS, *COUNT_COLUMNS,
                       *INTERVAL_COLUMNS, *EPISODE_COLUMNS)
EPISODE_HEADERS = {"episode_score": "Episode", "route_completion": "Route", "at_fault_collision_rate": "Collided"}
COMPARISON_COLUMNS = ("metric", "a", "b", "difference", "difference_low", "difference_high", "scenes", "verdict")
FLOAT_FORMAT = "%.6f"
DECIMALS = 6


def _report_path(run: PathLike) -> Path:
    path = Path(run)
    return path if path.is_file() else path / "report.csv"


@dataclass(frozen=True)
class Run:
    """One evaluation run as the leaderboard reads it: its key (agent, split, protocol, human filter),
    its scene rows and summary rows, and its per-scene values (``tables.scene_frame``)."""

    path: Path
    key: dict[str, object]
    scenes: pd.DataFrame
    summary: dict[str, pd.Series]
    per_scene: pd.DataFrame


def read_run(run: PathLike) -> Run:
    """A run directory (or its ``report.csv``) with the ``metadata.json`` beside the report; the stage
    scores per scene come from its ``scenes/`` (NaN, so no interval, where those files are missing)."""
    report_path = _report_path(run)
    if not report_path.exists():
        raise ReportError(f"{run}: no report.csv")
    meta = read_metadata(report_path.parent)
    if not meta:
        raise ReportError(f"{report_path.parent}: no metadata.json beside {report_path.name}")
    for key in ("agent", "split", "protocol"):
        if not meta.get(key):
            raise ReportError(f"{report_path.parent / 'metadata.json'}: no {key!r}")
    scenes, summary = split_report(read_report(report_path))
    key = {
        "agent": agent_label(str(meta["agent"]), meta.get("agent_args")),  # runs of one agent's arguments differ
        "split": str(meta["split"]),
        "protocol": str(meta["protocol"]),
        "human_filter": parse_bool(meta.get("human_filter", True)),
    }
    per_scene = scene_frame(scenes, scene_stage_scores(report_path.parent, scenes["token"]))
    return Run(Path(run), key, scenes, summary, per_scene)


def run_row(run: PathLike | Run) -> dict[str, object]:
    """One leaderboard row (without rank) from a run directory (or its ``report.csv``, or a read ``Run``): key
    columns from ``metadata.json`` beside the report, scores from the summary rows, counts from scene rows,
    the scores' intervals from the per-scene values."""
    run = run if isinstance(run, Run) else read_run(run)
    row: dict[str, object] = dict(run.key)
    for token in SCORE_COLUMNS:
        row[token] = float(run.summary[token]["score"])
    combined = run.summary[COMBINED_TOKEN]
    for column in SUB_METRIC_COLUMNS:
        row[column] = float(combined[column])
    row["valid_scenes"] = int(run.scenes["valid"].sum())
    row["scenes"] = len(run.scenes)
    for token in SCORE_COLUMNS:
        _, row[f"{token}_low"], row[f"{token}_high"] = mean_interval(run.per_scene[token])
    for column, values in episode_values(run).items():
        row[column], row[f"{column}_low"], row[f"{column}_high"] = mean_interval(values)
    return row


def episode_values(run: Run) -> dict[str, pd.Series]:
    """Per scene of a closed-loop-long run: the episode score, the route completion and whether the ego had an
    at-fault collision (1.0) or not; an invalid scene 0, 0 and 1. Empty for other protocols."""
    if run.key["protocol"] != "closed-loop-long" or "episode_score" not in run.scenes:
        return {}
    valid = run.scenes["valid"].astype(bool)
    number = {key: pd.to_numeric(run.scenes[key], errors="coerce").where(valid, 0.0)
              for key in ("episode_score", "route_completion")}
    collided = run.scenes["at_fault_collision_s"].astype(str).str.strip().ne("") | ~valid
    return {**number, "at_fault_collision_rate": collided.astype(float)}


def rank_rows(rows: Iterable[dict[str, object]], source: Sequence[object] | None = None) -> pd.DataFrame:
    """Rank rows by EPDMS (rounded to the CSV's 6 decimals; NaN last; ties share the best rank)
    within each split, protocol and human filter; sorted by split, rank, agent, protocol, human filter.
    Duplicate keys raise."""
    rows = list(rows)
    seen: dict[tuple, object] = {}
    for i, row in enumerate(rows):
        key = tuple(row[k] for k in KEY_COLUMNS)
        where = source[i] if source is not None else i
        if key in seen:
            raise ReportError(
                f"two runs for agent {key[0]!r}, split {key[1]!r}, protocol {key[2]!r}, human filter {key[3]}: "
                f"{seen[key]} and {where}"
            )
        seen[key] = where
    df = pd.DataFrame(rows, columns=[c for c in LEADERBOARD_COLUMNS if c != "rank"])
    if df.empty:
        return pd.DataFrame(columns=list(LEADERBOARD_COLUMNS))
    epdms = df[COMBINED_TOKEN].astype(float).round(DECIMALS)
    groups = [df["split"], df["protocol"], df["human_filter"]]
    df.insert(0, "rank", epdms.groupby(groups).rank(method="min", ascending=False, na_option="bottom"))
    df["rank"] = df["rank"].astype(int)
    df = df.sort_values(["split", "rank", "agent", "protocol", "human_filter"], kind="mergesort")
    return df[list(LEADERBOARD_COLUMNS)].reset_index(drop=True)


SETTING_KEYS = (("split", "splits"), ("protocol", "protocols"), ("human_filter", "human filters"))


def _other_setting(a: Run, b: Run) -> tuple[str, object, object] | None:
    """(what differs, a's value, b's value) of the first of split, protocol and human filter that differs."""
    return next(((what, a.key[key], b.key[key]) for key, what in SETTING_KEYS if a.key[key] != b.key[key]), None)


def comparable(runs: Sequence[Run]) -> None:
    """Refuse runs whose scores do not compare: other splits, protocols or human-filter settings, or other scene
    sets (a 4-scene subset beside a whole split) would be ranked in one table."""
    first = runs[0]
    for run in runs[1:]:
        other = _other_setting(first, run)
        if other is not None:
            raise ReportError(f"{first.path} and {run.path} are of different {other[0]} ({other[1]} and "
                              f"{other[2]}): their scores do not compare (--allow-mixed ranks each group on its own)")
        ours, theirs = set(first.scenes["token"]), set(run.scenes["token"])
        if ours != theirs:
            raise ReportError(f"{first.path} and {run.path} scored different scenes ({len(ours)} and {len(theirs)}, "
                              f"{len(ours & theirs)} in common): their scores do not compare (--allow-mixed ranks "
                              "them anyway, with their scene counts)")


def leaderboard(run_dirs: Iterable[PathLike], allow_mixed: bool = False) -> pd.DataFrame:
    """Merge runs (directories holding report.csv and metadata.json) into the ranked table, columns
    ``LEADERBOARD_COLUMNS``: rank, split, agent, protocol, human_filter, extended_pdm_score_combined,
    extended_pdm_score_stage_one, extended_pdm_score_stage_two, the nine ``*_stage_one`` and nine
    ``*_stage_two`` means, valid_scenes, scenes. Runs of other splits, protocols, human-filter settings or scene
    sets are refused (``comparable``) unless ``allow_mixed``; then each (split, protocol, human filter) is ranked
    on its own."""
    run_dirs = list(run_dirs)
    runs = [read_run(run) for run in run_dirs]
    if runs and not allow_mixed:
        comparable(runs)
    return rank_rows((run_row(run) for run in runs), source=[str(r) for r in run_dirs])


def to_csv(df: pd.DataFrame, path: PathLike) -> None:
    """Deterministic CSV: fixed column order, 6-decimal floats, NaN as empty, '\\n' line ends."""
    df.to_csv(path, index=False, float_format=FLOAT_FORMAT, lineterminator="\n", na_rep="")


def to_markdown(df: pd.DataFrame) -> str:
    """The leaderboard as Markdown, scores in percent with one decimal, the three scores with their 95 %
    interval (``85.3 [83.6, 86.9]``); sub-metric headers are the short NAVSIM names with the stage (NC-1 =
    NC of stage one). A line under the table says what the intervals are."""
    headers = ["Rank", "Split", "Agent", "Protocol", "EPDMS", "Stage 1", "Stage 2"]
    headers += [f"{SHORT_NAMES[n]}-1" for n in METRIC_NAMES] + [f"{SHORT_NAMES[n]}-2" for n in METRIC_NAMES]
    headers.append("Valid")
    episodes = [c for c in EPISODE_VALUES  # only where closed-loop-long rows are present
                if c in df and pd.to_numeric(df[c], errors="coerce").notna().any()]
    headers += [EPISODE_HEADERS[c] for c in episodes]

    def interval(r, column) -> str:  # a leaderboard CSV of before the intervals has no such columns
        low, high = (float(r.get(f"{column}_{end}", math.nan)) for end in ("low", "high"))
        return with_interval(float(r[column]), low, high)

    rows = []
    for _, r in df.iterrows():
        protocol = str(r["protocol"]) + ("" if parse_bool(r["human_filter"]) else " (no human filter)")
        rows.append(
            [str(int(r["rank"])), str(r["split"]), str(r["agent"]), protocol]
            + [interval(r, c) for c in SCORE_COLUMNS]
            + [percent(float(r[c])) for c in SUB_METRIC_COLUMNS]
            + [f"{int(r['valid_scenes'])}/{int(r['scenes'])}"]
            + [interval(r, c) if pd.notna(pd.to_numeric(r[c], errors="coerce")) else "" for c in episodes]
        )
    table = markdown_table(headers, rows, align=["r", "l", "l", "l"] + ["r"] * (len(headers) - 4))
    return table + f"\nIn brackets: the {NOTE}.\n"


def write_leaderboard(run_dirs: Iterable[PathLike], out_prefix: PathLike, allow_mixed: bool = False) -> pd.DataFrame:
    """Write ``out_prefix.csv`` and ``out_prefix.md`` (parent folders created); return the table."""
    df = leaderboard(run_dirs, allow_mixed)
    _write(out_prefix, df, to_markdown(df))
    return df


def read_leaderboard(path: PathLike) -> pd.DataFrame:
    """Read a leaderboard CSV written by :func:`write_leaderboard` (key columns as str / bool)."""
    df = pd.read_csv(path, dtype=str, keep_default_na=False)
    missing = [c for c in ("agent", "split") if c not in df.columns]
    if missing:
        raise ReportError(f"{path}: not a leaderboard CSV (no {', '.join(missing)} column)")
    for column in ("agent", "split", "protocol"):
        if column in df.columns:
            df[column] = df[column].astype(str)
    if "human_filter" in df.columns:
        df["human_filter"] = [parse_bool(v) for v in df["human_filter"]]
    for column in (*VALUE_COLUMNS, *COUNT_COLUMNS, *INTERVAL_COLUMNS, "rank"):
        if column in df.columns:
            df[column] = pd.to_numeric(df[column].replace("", math.nan), errors="coerce").astype(float)
    return df


def verdict(low: float, high: float) -> str:
    """Which run the interval of A - B favours: 'A better' when it lies above 0, 'B better' below, else 'no
    significant difference' (every score and sub-metric is better high); 'n/a' without an interval."""
    if math.isnan(low) or math.isnan(high):
        return "n/a"
    if low > 0:
        return "A better"
    if high < 0:
        return "B better"
    return "no significant difference"


@dataclass(frozen=True)
class Comparison:
    """The paired comparison of two runs: ``table`` has ``COMPARISON_COLUMNS``, one row per key of
    ``tables.METRIC_LABELS`` (``scenes`` is the pairs that entered that row: a sub-metric pairs only the
    scenes valid in both runs); ``paired`` / ``only_a`` / ``only_b`` count the scenes by run."""

    a: Run
    b: Run
    table: pd.DataFrame
    paired: int
    only_a: int
    only_b: int


def paired_comparison(run_a: PathLike, run_b: PathLike) -> Comparison:
    """A - B over the scenes both runs scored (matched by token): per metric the two means over the pairs,
    their difference with its paired bootstrap 95 % interval (``intervals.paired_difference``) and the
    verdict. Runs of different splits, protocols or human filters, or without a scene in common, raise."""
    a, b = read_run(run_a), read_run(run_b)
    other = _other_setting(a, b)
    if other is not None:
        raise ReportError(f"{run_a} and {run_b} are on different {other[0]} ({other[1]} and {other[2]}): "
                          "a paired comparison needs the same scenes scored the same way")
    in_b = set(b.per_scene.index)
    paired = [token for token in a.per_scene.index if token in in_b]
    if not paired:
        raise ReportError(f"{run_a} and {run_b} share no scenes: nothing to pair")
    rows = []
    for metric in METRIC_LABELS:
        values_a = a.per_scene.loc[paired, metric].to_numpy(float)
        values_b = b.per_scene.loc[paired, metric].to_numpy(float)
        both = ~(pd.isna(values_a) | pd.isna(values_b))
        difference, low, high = paired_difference(values_a, values_b)
        rows.append({
            "metric": metric,
            "a": float(values_a[both].mean()) if both.any() else math.nan,
            "b": float(values_b[both].mean()) if both.any() else math.nan,
            "difference": difference, "difference_low": low, "difference_high": high,
            "scenes": int(both.sum()), "verdict": verdict(low, high),
        })
    return Comparison(a, b, pd.DataFrame(rows, columns=list(COMPARISON_COLUMNS)), len(paired),
                      len(a.per_scene) - len(paired), len(b.per_scene) - len(paired))


def _signed_percent(value: float) -> str:
    """0.0361 -> '+3.6'; exactly 0 -> '0.0' (a tiny difference keeps its sign: '+0.0')."""
    if math.isnan(value):
        return "n/a"
    return "0.0" if value == 0 else f"{100.0 * value:+.1f}"


def comparison_markdown(comparison: Comparison) -> str:
    """The comparison as Markdown: which runs are A and B, the scene counts, the table (percent, one
    decimal) and a line saying what the interval is."""
    a, b = comparison.a, comparison.b
    human = "" if a.key["human_filter"] else ", no human filter"
    lines = [
        f"# {a.key['agent']} - {b.key['agent']} on {a.key['split']} ({a.key['protocol']}{human})",
        "",
        f"A = {a.path} ({a.key['agent']}), B = {b.path} ({b.key['agent']}). {comparison.paired} scenes paired; "
        f"{comparison.only_a} only in A, {comparison.only_b} only in B (left out).",
        "",
    ]
    rows = [[METRIC_LABELS[r["metric"]], percent(r["a"]), percent(r["b"]), _signed_percent(r["difference"]),
             "n/a" if math.isnan(r["difference_low"]) else
             f"[{_signed_percent(r['difference_low'])}, {_signed_percent(r['difference_high'])}]",
             str(r["scenes"]), r["verdict"]] for _, r in comparison.table.iterrows()]
    table = markdown_table(["Metric", "A", "B", "A - B", "95 % interval", "Scenes", "Verdict"], rows,
                           align=["l", "r", "r", "r", "r", "r", "l"])
    note = (f"A and B are the means over the paired scenes. The interval is the paired {NOTE}: one draw of "
            "scene indices serves both runs. Sub-metrics pair the scenes valid in both runs.")
    return "\n".join(lines) + "\n" + table + "\n" + note + "\n"


def _write(prefix: PathLike, df: pd.DataFrame, markdown: str) -> None:
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    to_csv(df, prefix.with_name(prefix.name + ".csv"))
    prefix.with_name(prefix.name + ".md").write_text(markdown, encoding="utf-8")


def leaderboard_main(argv: Sequence[str] | None = None) -> int:
    """``simdrive leaderboard RUN... [--out PREFIX]``: print the Markdown leaderboard; with --out
    also write PREFIX.csv and PREFIX.md. ``simdrive leaderboard --compare RUN_A RUN_B [--out PREFIX]``:
    the same for the paired comparison A - B instead. Exit 2 on unreadable or unpairable runs."""
    parser = argparse.ArgumentParser(
        prog="simdrive leaderboard",
        description="Merge evaluation runs (directories with report.csv and metadata.json) into a leaderboard "
        "ranked by EPDMS (runs of one split, protocol and scene set), or (--compare) compare two runs scene by scene.",
    )
    parser.add_argument("runs", nargs="*", metavar="RUN", help="run directory (or its report.csv)")
    parser.add_argument("--compare", nargs=2, metavar=("RUN_A", "RUN_B"),
                        help="instead of a leaderboard: the difference A - B of every score over the scenes both "
                             "runs scored, with its paired bootstrap 95 %% interval")
    parser.add_argument("--out", metavar="PREFIX", help="also write PREFIX.csv and PREFIX.md")
    parser.add_argument("--allow-mixed", action="store_true",
                        help="rank runs of other splits, protocols, human-filter settings or scene sets in one "
                             "table (each split, protocol and human filter ranked on its own); refused otherwise")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.compare and args.runs:
        parser.error("--compare takes exactly its two runs; give no other RUN")
    if not args.compare and not args.runs:
        parser.error("give the runs to merge (RUN...) or --compare RUN_A RUN_B")
    try:
        if args.compare:
            comparison = paired_comparison(*args.compare)
            df, markdown = comparison.table, comparison_markdown(comparison)
        else:
            df = leaderboard(args.runs, args.allow_mixed)
            markdown = to_markdown(df)
        if args.out:
            _write(args.out, df, markdown)
    except (ReportError, OSError, ValueError) as exc:
        print(f"simdrive leaderboard: error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(markdown)
    if args.out:
        print(f"wrote {args.out}.csv and {args.out}.md", file=sys.stderr)
    return 0
