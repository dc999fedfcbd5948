"""The leaderboard: several evaluation runs merged into one ranked table (CSV and Markdown).

One row per agent x split x protocol (x human filter): the combined EPDMS, the stage-one and
stage-two scores, the 18 sub-metric means and the valid / total scene counts, read from each run's
``report.csv`` summary rows and ``metadata.json``. Rows are ranked by EPDMS within each split.
``simdrive leaderboard RUN... [--out PREFIX]`` is :func:`leaderboard_main`.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import pandas as pd

from simdrive.metrics import COMBINED_TOKEN, METRIC_NAMES, STAGE_ONE_TOKEN, STAGE_TWO_TOKEN

from .tables import (
    SHORT_NAMES,
    SUB_METRIC_COLUMNS,
    PathLike,
    ReportError,
    markdown_table,
    parse_bool,
    percent,
    read_metadata,
    read_report,
    split_report,
)

KEY_COLUMNS = ("agent", "split", "protocol", "human_filter")
SCORE_COLUMNS = (COMBINED_TOKEN, STAGE_ONE_TOKEN, STAGE_TWO_TOKEN)
VALUE_COLUMNS = (*SCORE_COLUMNS, *SUB_METRIC_COLUMNS)  # all in [0, 1] (or NaN)
COUNT_COLUMNS = ("valid_scenes", "scenes")
LEADERBOARD_COLUMNS = ("rank", "split", "agent", "protocol", "human_filter", *VALUE_COLUMNS, *COUNT_COLUMNS)
FLOAT_FORMAT = "%.6f"
DECIMALS = 6


def _report_path(run: PathLike) -> Path:
    path = Path(run)
    return path if path.is_file() else path / "report.csv"


def run_row(run: PathLike) -> dict[str, object]:
    """One leaderboard row (without rank) from a run directory (or its ``report.csv``): key columns
    from ``metadata.json`` beside the report, scores from the summary rows, counts from scene rows."""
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
    row: dict[str, object] = {
        "agent": str(meta["agent"]),
        "split": str(meta["split"]),
        "protocol": str(meta["protocol"]),
        "human_filter": parse_bool(meta.get("human_filter", True)),
    }
    for token in SCORE_COLUMNS:
        row[token] = float(summary[token]["score"])
    combined = summary[COMBINED_TOKEN]
    for column in SUB_METRIC_COLUMNS:
        row[column] = float(combined[column])
    row["valid_scenes"] = int(scenes["valid"].sum())
    row["scenes"] = len(scenes)
    return row


def rank_rows(rows: Iterable[dict[str, object]], source: Sequence[object] | None = None) -> pd.DataFrame:
    """Rank rows by EPDMS (rounded to the CSV's 6 decimals; NaN last; ties share the best rank)
    within each split; sorted by split, rank, agent, protocol, human filter. Duplicate keys raise."""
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
    df.insert(0, "rank", epdms.groupby(df["split"]).rank(method="min", ascending=False, na_option="bottom"))
    df["rank"] = df["rank"].astype(int)
    df = df.sort_values(["split", "rank", "agent", "protocol", "human_filter"], kind="mergesort")
    return df[list(LEADERBOARD_COLUMNS)].reset_index(drop=True)


def leaderboard(run_dirs: Iterable[PathLike]) -> pd.DataFrame:
    """Merge runs (directories holding report.csv and metadata.json) into the ranked table, columns
    ``LEADERBOARD_COLUMNS``: rank, split, agent, protocol, human_filter, extended_pdm_score_combined,
    extended_pdm_score_stage_one, extended_pdm_score_stage_two, the nine ``*_stage_one`` and nine
    ``*_stage_two`` means, valid_scenes, scenes."""
    run_dirs = list(run_dirs)
    return rank_rows((run_row(run) for run in run_dirs), source=[str(r) for r in run_dirs])


def to_csv(df: pd.DataFrame, path: PathLike) -> None:
    """Deterministic CSV: fixed column order, 6-decimal floats, NaN as empty, '\\n' line ends."""
    df.to_csv(path, index=False, float_format=FLOAT_FORMAT, lineterminator="\n", na_rep="")


def to_markdown(df: pd.DataFrame) -> str:
    """The leaderboard as Markdown, scores in percent with one decimal; sub-metric headers are the
    short NAVSIM names with the stage (NC-1 = NC of stage one)."""
    headers = ["Rank", "Split", "Agent", "Protocol", "EPDMS", "Stage 1", "Stage 2"]
    headers += [f"{SHORT_NAMES[n]}-1" for n in METRIC_NAMES] + [f"{SHORT_NAMES[n]}-2" for n in METRIC_NAMES]
    headers.append("Valid")
    rows = []
    for _, r in df.iterrows():
        protocol = str(r["protocol"]) + ("" if parse_bool(r["human_filter"]) else " (no human filter)")
        rows.append(
            [str(int(r["rank"])), str(r["split"]), str(r["agent"]), protocol]
            + [percent(float(r[c])) for c in VALUE_COLUMNS]
            + [f"{int(r['valid_scenes'])}/{int(r['scenes'])}"]
        )
    return markdown_table(headers, rows, align=["r", "l", "l", "l"] + ["r"] * (len(headers) - 4))


def write_leaderboard(run_dirs: Iterable[PathLike], out_prefix: PathLike) -> pd.DataFrame:
    """Write ``out_prefix.csv`` and ``out_prefix.md`` (parent folders created); return the table."""
    df = leaderboard(run_dirs)
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    to_csv(df, prefix.with_name(prefix.name + ".csv"))
    prefix.with_name(prefix.name + ".md").write_text(to_markdown(df), encoding="utf-8")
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
    for column in (*VALUE_COLUMNS, *COUNT_COLUMNS, "rank"):
        if column in df.columns:
            df[column] = pd.to_numeric(df[column].replace("", math.nan), errors="coerce").astype(float)
    return df


def leaderboard_main(argv: Sequence[str] | None = None) -> int:
    """``simdrive leaderboard RUN... [--out PREFIX]``: print the Markdown leaderboard; with --out
    also write PREFIX.csv and PREFIX.md. Exit 2 on unreadable runs."""
    parser = argparse.ArgumentParser(
        prog="simdrive leaderboard",
        description="Merge evaluation runs (directories with report.csv and metadata.json) into a leaderboard "
        "ranked by EPDMS within each split.",
    )
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run directory (or its report.csv)")
    parser.add_argument("--out", metavar="PREFIX", help="also write PREFIX.csv and PREFIX.md")
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:
        df = write_leaderboard(args.runs, args.out) if args.out else leaderboard(args.runs)
    except (ReportError, OSError, ValueError) as exc:
        print(f"simdrive leaderboard: error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(to_markdown(df))
    if args.out:
        print(f"wrote {args.out}.csv and {args.out}.md", file=sys.stderr)
    return 0
