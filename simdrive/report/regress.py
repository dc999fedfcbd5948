"""Score regression: compare a candidate evaluation with a baseline, per agent / split.

``simdrive regress --baseline FILE --candidate FILE [--tolerance T]``. FILE is a leaderboard CSV
(``simdrive leaderboard --out``) or a run's ``report.csv`` (agent, split and protocol then come from
the ``metadata.json`` beside it; a run directory works too). Every entry (agent, split, protocol,
human filter) of the baseline must be in the candidate, every score column either side has must be on both
(a column neither reader knows is an error), and each of its scores and sub-metric means
(values in [0, 1], compared after rounding to the CSV's 6 decimals) must stay within the absolute
tolerance; NaN equals NaN. The scene counts (``scenes``, ``valid_scenes``) must be equal. Exit 0 with
a one-line OK, 1 with a diff table, 2 on unreadable input: a missing or malformed file, a non-numeric
score or count cell (empty and 'nan' are NaN), or a baseline that compares nothing (no entries or no
score columns).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .leaderboard import (
    COUNT_COLUMNS,
    DECIMALS,
    KEY_COLUMNS,
    LEADERBOARD_COLUMNS,
    VALUE_COLUMNS,
    rank_rows,
    read_leaderboard,
    run_row,
)
from .tables import NUMERIC_COLUMNS, SUMMARY_TOKENS, PathLike, ReportError, markdown_table

DEFAULT_TOLERANCE = 0.01


@dataclass(frozen=True)
class Difference:
    """One thing that moved: ``metric`` is a leaderboard column; ``reason`` is 'moved' (|delta| beyond
    the tolerance), 'nan' (NaN on one side only), 'count' (scene counts differ), 'missing column'
    (the candidate lacks the column), 'missing in baseline' (the baseline lacks a score the candidate has)
    or 'missing' (the candidate lacks the whole entry; metric '')."""

    agent: str
    split: str
    protocol: str | None
    human_filter: bool | None
    metric: str
    baseline: float
    candidate: float
    delta: float
    reason: str = "moved"

    @property
    def entry(self) -> str:
        text = f"{self.agent} / {self.split}"
        if self.protocol is not None:
            text += f" / {self.protocol}"
        if self.human_filter is False:
            text += " (no human filter)"
        return text


def load_scores(path: PathLike) -> pd.DataFrame:
    """A leaderboard-shaped DataFrame from a leaderboard CSV, a run's report.csv or a run directory; an empty,
    binary or unparsable file is an error that names it."""
    path = Path(path)
    if path.is_file() and path.stat().st_size == 0:
        raise ReportError(f"{path}: empty file (a leaderboard CSV or a run's report.csv was expected)")
    try:
        return _load_scores(path)
    except UnicodeDecodeError:
        raise ReportError(f"{path}: not a text file (a leaderboard CSV or a run's report.csv was expected)") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise ReportError(f"{path}: not a readable CSV ({str(exc).strip().splitlines()[0]})") from None


def _load_scores(path: Path) -> pd.DataFrame:
    if path.is_dir() or (path.exists() and _is_report(path)):
        df = rank_rows([run_row(path)], source=[str(path)])
        _check_numbers(path / "report.csv" if path.is_dir() else path, ("token",), NUMERIC_COLUMNS, SUMMARY_TOKENS)
        return df
    if not path.exists():
        raise ReportError(f"{path}: no such file")
    df = read_leaderboard(path)
    unknown = [c for c in df.columns if c not in LEADERBOARD_COLUMNS]
    if unknown:  # a misspelt score column would be compared with nothing, silently
        raise ReportError(f"{path}: unknown column {unknown[0]!r} (not one of a leaderboard's: "
                          f"{', '.join(LEADERBOARD_COLUMNS[:6])}, ...; `simdrive leaderboard --out` writes one)")
    _check_numbers(path, KEY_COLUMNS, (*VALUE_COLUMNS, *COUNT_COLUMNS))
    return df


def _check_numbers(path: Path, keys: Sequence[str], columns: Sequence[str], tokens: Sequence[str] | None = None):
    """Refuse a non-numeric cell in ``columns`` (of the rows whose token is in ``tokens``): the readers
    turn it into NaN, which would be reported as a 'nan' difference (or pass against NaN)."""
    raw = pd.read_csv(path, dtype=str, keep_default_na=False)
    if tokens is not None:
        raw = raw[raw["token"].isin(tokens)]
    for column in (c for c in columns if c in raw.columns):
        text = raw[column].str.strip()
        bad = pd.to_numeric(text, errors="coerce").isna() & (text != "") & (text.str.lower() != "nan")
        if bad.any():
            i = bad.idxmax()
            key = ", ".join(f"{k}={raw.at[i, k]}" for k in keys if k in raw.columns)
            raise ReportError(f"{path}: malformed value {raw.at[i, column]!r} in column {column!r} of row {key}")


def _check_baseline(df: pd.DataFrame, path: PathLike) -> None:
    """A baseline that compares nothing would pass every candidate: refuse it."""
    if df.empty:
        raise ReportError(f"{path}: baseline has no entries, nothing to compare")
    if not any(c in df.columns for c in VALUE_COLUMNS):
        raise ReportError(f"{path}: baseline has no score columns (e.g. {VALUE_COLUMNS[0]}), nothing to compare")


def _entries_of(baseline: pd.DataFrame, candidate: pd.DataFrame, baseline_path, candidate_path) -> pd.DataFrame:
    """The baseline's entries that the candidate has; none in common is an error (it would compare nothing)."""
    keys = _key_columns(baseline, candidate)
    present = {tuple(row[k] for k in keys) for _, row in candidate.iterrows()}
    kept = baseline[[tuple(row[k] for k in keys) in present for _, row in baseline.iterrows()]]
    if kept.empty:
        raise ReportError(f"{candidate_path}: none of its entries is in the baseline {baseline_path}")
    return kept.reset_index(drop=True)


def _is_report(path: Path) -> bool:
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    return "token" in header and "score" in header


def _key_columns(baseline: pd.DataFrame, candidate: pd.DataFrame) -> list[str]:
    return [c for c in KEY_COLUMNS if c in baseline.columns and c in candidate.columns]


def _rounded(value) -> float:
    value = float(value)
    return value if math.isnan(value) or math.isinf(value) else round(value, DECIMALS)


def compare(baseline_df: pd.DataFrame, candidate_df: pd.DataFrame, tolerance: float = DEFAULT_TOLERANCE) -> list[
    Difference
]:
    """Every difference of the candidate against the baseline, in baseline row order then column order.
    Entries are matched on agent and split (and protocol / human filter where both tables have them);
    candidate entries absent from the baseline are ignored."""
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance}")
    keys = _key_columns(baseline_df, candidate_df)
    for name, df in (("baseline", baseline_df), ("candidate", candidate_df)):
        duplicated = df.duplicated(subset=keys, keep=False)
        if duplicated.any():
            first = df[duplicated].iloc[0]
            raise ReportError(f"{name} has several rows for {', '.join(f'{k}={first[k]}' for k in keys)}")
    index = {tuple(row[k] for k in keys): row for _, row in candidate_df.iterrows()}
    # a score either side has: one the baseline lacks cannot pass unseen (its EPDMS could move freely)
    value_columns = [c for c in VALUE_COLUMNS if c in baseline_df.columns or c in candidate_df.columns]
    count_columns = [c for c in COUNT_COLUMNS if c in baseline_df.columns]
    differences: list[Difference] = []
    for _, base in baseline_df.iterrows():
        key = tuple(base[k] for k in keys)
        ident = {
            "agent": str(base["agent"]),
            "split": str(base["split"]),
            "protocol": str(base["protocol"]) if "protocol" in keys else None,
            "human_filter": bool(base["human_filter"]) if "human_filter" in keys else None,
        }
        cand = index.get(key)
        if cand is None:
            differences.append(Difference(**ident, metric="", baseline=math.nan, candidate=math.nan,
                                          delta=math.nan, reason="missing"))
            continue
        for column in value_columns + count_columns:
            if column not in base.index:
                differences.append(Difference(**ident, metric=column, baseline=math.nan,
                                              candidate=_rounded(cand[column]), delta=math.nan,
                                              reason="missing in baseline"))
                continue
            b = _rounded(base[column])
            if column not in cand.index:
                differences.append(Difference(**ident, metric=column, baseline=b, candidate=math.nan,
                                              delta=math.nan, reason="missing column"))
                continue
            c = _rounded(cand[column])
            if math.isnan(b) and math.isnan(c):
                continue
            if math.isnan(b) or math.isnan(c):
                differences.append(Difference(**ident, metric=column, baseline=b, candidate=c,
                                              delta=math.nan, reason="nan"))
                continue
            delta = c - b
            if column in count_columns:
                if delta != 0:
                    differences.append(Difference(**ident, metric=column, baseline=b, candidate=c,
                                                  delta=delta, reason="count"))
            elif abs(delta) > tolerance + 1e-12:
                differences.append(Difference(**ident, metric=column, baseline=b, candidate=c, delta=delta))
    return differences


def _number(value: float, count: bool = False, signed: bool = False) -> str:
    if math.isnan(value):
        return "nan"
    if count:
        return f"{value:+.0f}" if signed else f"{value:.0f}"
    return f"{value:+.6f}" if signed else f"{value:.6f}"


def format_differences(differences: Sequence[Difference]) -> str:
    """A Markdown table: agent, split, protocol, metric, baseline, candidate, delta, reason."""
    rows = []
    for d in differences:
        count = d.metric in COUNT_COLUMNS
        protocol = "" if d.protocol is None else d.protocol + (" (no human filter)" if d.human_filter is False else "")
        if d.reason == "missing":
            rows.append([d.agent, d.split, protocol, "(entire entry)", "present", "missing", "", d.reason])
            continue
        rows.append([
            d.agent, d.split, protocol, d.metric, _number(d.baseline, count), _number(d.candidate, count),
            _number(d.delta, count, signed=True), d.reason,
        ])
    headers = ["agent", "split", "protocol", "metric", "baseline", "candidate", "delta", "reason"]
    return markdown_table(headers, rows, align=["l", "l", "l", "l", "r", "r", "r", "l"])


def _max_delta(baseline: pd.DataFrame, candidate: pd.DataFrame) -> tuple[float, str]:
    keys = _key_columns(baseline, candidate)
    index = {tuple(row[k] for k in keys): row for _, row in candidate.iterrows()}
    best, where = 0.0, ""
    for _, base in baseline.iterrows():
        cand = index.get(tuple(base[k] for k in keys))
        if cand is None:
            continue
        for column in VALUE_COLUMNS:
            if column in base.index and column in cand.index:
                b, c = _rounded(base[column]), _rounded(cand[column])
                if not (math.isnan(b) or math.isnan(c)) and abs(c - b) > best:
                    best, where = abs(c - b), f"{base['agent']}/{base['split']} {column}"
    return best, where


def regress_main(argv: Sequence[str] | None = None) -> int:
    """``simdrive regress --baseline FILE --candidate FILE [--tolerance T]``."""
    parser = argparse.ArgumentParser(
        prog="simdrive regress",
        description="Fail when a score or sub-metric of any agent/split of the baseline moves beyond the tolerance "
        "in the candidate (or is missing). FILE: a leaderboard CSV or a run's report.csv (metadata.json beside it).",
    )
    parser.add_argument("--baseline", required=True, metavar="FILE")
    parser.add_argument("--candidate", required=True, metavar="FILE")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE, metavar="T",
                        help=f"absolute tolerance on scores in [0, 1] (default {DEFAULT_TOLERANCE})")
    parser.add_argument("--only-candidate", action="store_true",
                        help="check only the baseline entries the candidate has (a run of some of the agents); "
                             "it must still have at least one")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if not (args.tolerance >= 0 and math.isfinite(args.tolerance)):
        parser.error(f"--tolerance must be a finite number >= 0, got {args.tolerance}")
    try:
        baseline = load_scores(args.baseline)
        _check_baseline(baseline, args.baseline)
        candidate = load_scores(args.candidate)
        if args.only_candidate:
            baseline = _entries_of(baseline, candidate, args.baseline, args.candidate)
        differences = compare(baseline, candidate, args.tolerance)
    except (ReportError, OSError, ValueError) as exc:
        print(f"simdrive regress: error: {exc}", file=sys.stderr)
        return 2
    if differences:
        entries = {d.entry for d in differences}
        print(f"REGRESSION: {len(differences)} difference(s) in {len(entries)} of {len(baseline)} baseline "
              f"entr{'y' if len(baseline) == 1 else 'ies'} (tolerance {args.tolerance:g}; "
              f"baseline {args.baseline}, candidate {args.candidate})")
        print(format_differences(differences), end="")
        return 1
    values = len(baseline) * len([c for c in VALUE_COLUMNS if c in baseline.columns])
    best, where = _max_delta(baseline, candidate)
    detail = f"; max |delta| {best:.6f} ({where})" if where else ""
    print(f"OK: {len(baseline)} entr{'y' if len(baseline) == 1 else 'ies'}, {values} values within tolerance "
          f"{args.tolerance:g}{detail}")
    return 0
