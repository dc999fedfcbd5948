"""Reports: the DiffVLA-style summary table, the family breakdown, the leaderboard (with its bootstrap
intervals), `leaderboard --compare` and `regress`."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from simdrive.metrics import (
    COMBINED_TOKEN,
    METRIC_NAMES,
    STAGE_ONE_TOKEN,
    STAGE_TWO_TOKEN,
    SubMetrics,
    epdms_scene,
    invalid_scene,
    report_rows,
)

from simdrive.report import (
    LEADERBOARD_COLUMNS,
    compare,
    family_breakdown,
    leaderboard_main,
    regress_main,
    summary_table,
    write_leaderboard,
    write_summary,
)
from simdrive.report.intervals import bootstrap_interval, paired_difference
from simdrive.report.leaderboard import (
    EPISODE_COLUMNS,
    INTERVAL_COLUMNS,
    leaderboard,
    paired_comparison,
    read_leaderboard,
    to_markdown,
)
from simdrive.report.regress import load_scores
from simdrive.report.tables import ReportError

SHORT = ("NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC", "EC")


def sub(**overrides) -> SubMetrics:
    values = dict.fromkeys(METRIC_NAMES, 1.0)
    values.update(overrides)
    return SubMetrics(**values)


def s2(**overrides) -> SubMetrics:
    return sub(two_frame_extended_comfort=math.nan, **overrides)


def scene(token, family, quality=1.0, seed=0, agent="cv", **overrides):
    """A valid scene whose ego progress is ``quality`` in every frame, with overrides for stage one."""
    extra = {"scenario": family, "seed": seed, "agent": agent}
    orig = sub(ego_progress=quality, **overrides)
    prev = sub(ego_progress=quality, lane_keeping=0.5)
    return epdms_scene(token, orig, prev, [s2(ego_progress=quality), s2()], [s2(), s2(ego_progress=quality)],
                       now_weights=[0.75, 0.25], extra=extra)


def bad(token, family, agent="cv"):
    return invalid_scene(token, "agent raised RuntimeError", extra={"scenario": family, "seed": 0, "agent": agent})


def write_csv(path, rows, style="csv"):
    """Write report rows as the runner might: the csv module (floats as repr, NaN as 'nan') or pandas
    (NaN as empty)."""
    if style == "pandas":
        pd.DataFrame(rows).to_csv(path, index=False, lineterminator="\n")
        return
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_run(root, name, scenes, agent="cv", split="navtest-mini", protocol="two-stage", human_filter=True,
              style="csv", scene_files=True):
    """A run folder as `simdrive eval` writes it: report.csv, metadata.json and (unless ``scene_files`` is
    False) scenes/<token>.json, where the per-scene stage scores live."""
    run = root / name
    run.mkdir(parents=True)
    rows = report_rows(scenes)
    write_csv(run / "report.csv", rows, style)
    if scene_files:
        (run / "scenes").mkdir()
        for s in scenes:
            payload = {"token": s.token, "valid": s.valid, "stage_one": dict(s.stage_one),
                       "stage_two": dict(s.stage_two), "stage_one_score": s.stage_one_score,
                       "stage_two_score": s.stage_two_score, "score": s.score, "error": s.error, "extra": s.extra}
            (run / "scenes" / f"{s.token}.json").write_text(json.dumps(payload), encoding="utf-8")
    meta = {
        "agent": agent,
        "split": split,
        "protocol": protocol,
        "human_filter": human_filter,
        "scenes": len(scenes),
        "valid_scenes": sum(s.valid for s in scenes),
        "durations": {"total_s": 1.25},
    }
    (run / "metadata.json").write_text(json.dumps(meta), encoding="utf-8")
    return run


def table_cells(markdown: str) -> list[list[str]]:
    lines = [line for line in markdown.strip().splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]


def pct(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{100 * value:.1f}"


def with_interval(value: float, values) -> str:
    """What a table cell should say: the value and the bootstrap interval of ``values`` (NaN dropped)."""
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return pct(value)
    low, high = bootstrap_interval(values)
    return f"{pct(value)} [{pct(low)}, {pct(high)}]"


def value_of(cell: str) -> str:
    """'63.3 [60.1, 66.4]' -> '63.3'."""
    return cell.split(" [")[0]


def interval_of(cell: str) -> tuple[float, float, float]:
    """'63.3 [60.1, 66.4]' -> (63.3, 60.1, 66.4)."""
    found = re.fullmatch(r"([-\d.]+) \[([-\d.]+), ([-\d.]+)\]", cell)
    assert found, cell
    return tuple(float(x) for x in found.groups())


@pytest.fixture
def mixed_scenes():
    return [
        scene("a1", "highway", 1.0),
        scene("a2", "highway", 0.4, no_at_fault_collisions=0.0),
        bad("a3", "highway"),
        scene("b1", "merge", 0.7, drivable_area_compliance=0.0),
        scene("b2", "merge", 0.9),
    ]


# --- summary table ---------------------------------------------------------------------------------


@pytest.mark.parametrize("style", ["csv", "pandas"])
def test_summary_table_numbers_equal_the_csv(tmp_path, mixed_scenes, style):
    run = write_run(tmp_path, "run", mixed_scenes, style=style)
    rows = report_rows(mixed_scenes)
    combined = next(r for r in rows if r["token"] == COMBINED_TOKEN)
    summary = {r["token"]: r for r in rows[-3:]}
    cells = table_cells(summary_table(run / "report.csv"))
    valid = [s for s in mixed_scenes if s.valid]
    # the intervals from the scene results themselves, not from report.csv: an invalid scene's score counts 0
    expected = [
        ["EPDMS", with_interval(combined["score"], [s.score if s.valid else 0.0 for s in mixed_scenes])],
        ["Stage one", with_interval(summary[STAGE_ONE_TOKEN]["score"], [s.stage_one_score for s in mixed_scenes])],
        ["Stage two", with_interval(summary[STAGE_TWO_TOKEN]["score"], [s.stage_two_score for s in mixed_scenes])],
    ]
    names = list(zip(SHORT, METRIC_NAMES, strict=True))
    expected += [[f"{s} (stage one)", with_interval(combined[f"{n}_stage_one"], [v.stage_one[n] for v in valid])]
                 for s, n in names]
    expected += [[f"{s} (stage two)", with_interval(combined[f"{n}_stage_two"], [v.stage_two[n] for v in valid])]
                 for s, n in names]
    assert cells == expected
    assert cells[-1] == ["EC (stage two)", "n/a"]  # stage two has no partner frame
    assert value_of(cells[3][1]) == "87.5"  # NC stage one: (1 + 0.5 + 1 + 1) / 4 valid scenes
    for _, cell in cells[:-1]:
        value, low, high = interval_of(cell)
        assert low <= value <= high


def test_summary_table_without_scene_files_has_no_stage_intervals(tmp_path, mixed_scenes):
    run = write_run(tmp_path, "run", mixed_scenes, scene_files=False)
    cells = dict(table_cells(summary_table(run / "report.csv")))
    summary = {r["token"]: r for r in report_rows(mixed_scenes)[-3:]}
    assert cells["Stage one"] == pct(summary[STAGE_ONE_TOKEN]["score"])  # the value, no interval
    assert cells["Stage two"] == pct(summary[STAGE_TWO_TOKEN]["score"])
    assert "[" in cells["EPDMS"] and "[" in cells["NC (stage one)"]  # from report.csv's columns alone


def test_summary_interval_of_a_constant_column_has_zero_width(tmp_path):
    run = write_run(tmp_path, "run", [scene(f"t{i}", "highway", 0.5) for i in range(6)])
    cells = dict(table_cells(summary_table(run / "report.csv")))
    value, low, high = interval_of(cells["EP (stage one)"])
    assert value == low == high == 50.0
    assert cells["NC (stage one)"] == "100.0 [100.0, 100.0]"


def test_summary_table_hand_written_csv(tmp_path):
    header = ["token", "valid", *(f"{n}_stage_one" for n in METRIC_NAMES), *(f"{n}_stage_two" for n in METRIC_NAMES),
              "score", "scenario", "seed", "agent", "error"]
    values = {f"{n}_stage_one": 0.5 + 0.05 * i for i, n in enumerate(METRIC_NAMES)}
    values.update({f"{n}_stage_two": 0.1 + 0.01 * i for i, n in enumerate(METRIC_NAMES)})
    values["two_frame_extended_comfort_stage_two"] = ""
    lines = [",".join(header)]
    lines.append(",".join(["t0", "True"] + ["1.0"] * 18 + ["0.9", "highway", "1", "cv", ""]))
    for token, score in ((STAGE_ONE_TOKEN, 0.95), (STAGE_TWO_TOKEN, 0.7), (COMBINED_TOKEN, 0.8123)):
        row = [token, "True"]
        row += [str(values[c]) for c in header[2:20]] + [str(score), "", "", "", ""]
        lines.append(",".join(row))
    path = tmp_path / "report.csv"
    path.write_text("\n".join(lines) + "\n")
    cells = {label: value_of(cell) for label, cell in table_cells(summary_table(path))}
    assert cells["EPDMS"] == "81.2" and cells["Stage one"] == "95.0" and cells["Stage two"] == "70.0"
    assert cells["NC (stage one)"] == "50.0" and cells["EC (stage one)"] == "90.0"
    assert cells["TTC (stage two)"] == "15.0" and cells["EC (stage two)"] == "n/a"
    assert len(cells) == 21


def test_summary_table_needs_summary_rows(tmp_path, mixed_scenes):
    rows = report_rows(mixed_scenes)[:-3]
    write_csv(tmp_path / "report.csv", rows)
    with pytest.raises(ReportError, match=COMBINED_TOKEN):
        summary_table(tmp_path / "report.csv")


# --- family breakdown ------------------------------------------------------------------------------


def test_family_breakdown_counts_invalid_scenes_as_zero(tmp_path, mixed_scenes):
    run = write_run(tmp_path, "run", mixed_scenes)
    cells = {row[0]: row for row in table_cells(family_breakdown(run / "report.csv"))}
    assert list(cells) == ["highway", "merge", "all"]
    highway = [s for s in mixed_scenes if s.extra["scenario"] == "highway"]
    assert cells["highway"][1:3] == ["3", "2"]
    highway_scores = [highway[0].score, highway[1].score, 0.0]
    assert cells["highway"][3] == with_interval(sum(highway_scores) / 3, highway_scores)
    assert cells["highway"][4] == "75.0 [50.0, 100.0]"  # NC stage one over the two valid scenes: (1 + 0.5) / 2
    assert cells["merge"][1:3] == ["2", "2"] and value_of(cells["merge"][5]) == "75.0"  # DAC
    combined = report_rows(mixed_scenes)[-1]
    assert cells["all"][1:3] == ["5", "4"] and value_of(cells["all"][3]) == pct(combined["score"])


def test_write_summary(tmp_path, mixed_scenes):
    run = write_run(tmp_path, "run", mixed_scenes, agent="pdm_closed", human_filter=False)
    path = write_summary(run)
    text = path.read_text()
    assert path == run / "summary.md"
    assert "pdm_closed on navtest-mini (two-stage, no human filter)" in text
    assert "4 of 5 scenes valid" in text
    assert summary_table(run / "report.csv") in text and family_breakdown(run / "report.csv") in text
    assert "percentile bootstrap interval over the scenes (2000 resamples, seed 0)" in text
    assert write_summary(run).read_text() == text  # seeded: the same intervals every time


# --- leaderboard -----------------------------------------------------------------------------------


@pytest.fixture
def runs(tmp_path):
    root = tmp_path / "runs"
    return [
        write_run(root, "cv", [scene("a", "highway", 0.2, agent="cv"), bad("b", "highway", "cv")], agent="cv"),
        write_run(root, "pdm", [scene("a", "highway", 1.0), scene("b", "highway", 0.9)], agent="pdm_closed"),
        write_run(root, "human", [scene("a", "highway", 0.8), scene("b", "merge", 0.9)], agent="human"),
        write_run(root, "pdm_full", [scene("a", "highway", 0.5)], agent="pdm_closed", split="navtest"),
        write_run(root, "cv_full", [scene("a", "highway", 0.6)], agent="cv", split="navtest"),
    ]


def test_leaderboard_ranks_by_epdms_within_split_and_merges(runs):
    df = leaderboard(runs, allow_mixed=True)
    assert list(df.columns) == list(LEADERBOARD_COLUMNS)
    assert list(zip(df["split"], df["agent"], df["rank"], strict=True)) == [
        ("navtest", "cv", 1),
        ("navtest", "pdm_closed", 2),
        ("navtest-mini", "pdm_closed", 1),
        ("navtest-mini", "human", 2),
        ("navtest-mini", "cv", 3),
    ]
    cv = df[(df["agent"] == "cv") & (df["split"] == "navtest-mini")].iloc[0]
    rows = pd.read_csv(runs[0] / "report.csv").set_index("token")
    assert (cv["valid_scenes"], cv["scenes"]) == (1, 2)
    assert cv["extended_pdm_score_combined"] == pytest.approx(rows.loc[COMBINED_TOKEN, "score"])
    assert cv["extended_pdm_score_stage_one"] == pytest.approx(rows.loc[STAGE_ONE_TOKEN, "score"])
    assert cv["ego_progress_stage_one"] == pytest.approx(0.2)
    assert math.isnan(cv["two_frame_extended_comfort_stage_two"])


def test_leaderboard_rejects_two_runs_of_one_entry(tmp_path, runs):
    again = write_run(tmp_path / "more", "cv", [scene("a", "highway"), scene("b", "highway")], agent="cv")
    with pytest.raises(ReportError, match="two runs"):
        leaderboard([runs[0], again])


def test_leaderboard_refuses_runs_that_do_not_compare_unless_mixed_is_allowed(tmp_path, runs, capsys):
    """Other protocols, splits or scene sets in one ranked table are refused, naming both runs; --allow-mixed ranks
    each split x protocol on its own."""
    closed = write_run(tmp_path / "more", "cl", [scene("a", "highway"), scene("b", "highway")], agent="cv",
                       protocol="closed-loop")
    subset = write_run(tmp_path / "more", "pdm4", [scene("a", "highway", 1.0)], agent="pdm_closed")
    with pytest.raises(ReportError, match="different protocols"):
        leaderboard([runs[0], closed])
    with pytest.raises(ReportError, match="different splits"):
        leaderboard([runs[0], runs[3]])
    with pytest.raises(ReportError, match=r"scored different scenes \(2 and 1, 1 in common\)"):
        leaderboard([runs[0], subset])
    assert leaderboard_main([str(runs[0]), str(subset)]) == 2
    assert "--allow-mixed" in capsys.readouterr().err
    df = leaderboard([runs[0], closed, runs[1]], allow_mixed=True)
    assert sorted(zip(df["protocol"], df["agent"], df["rank"], strict=True)) == [
        ("closed-loop", "cv", 1), ("two-stage", "cv", 2), ("two-stage", "pdm_closed", 1)]


def test_write_leaderboard_is_deterministic(tmp_path, runs):
    write_leaderboard(runs, tmp_path / "a" / "board", allow_mixed=True)
    write_leaderboard(list(reversed(runs)), tmp_path / "b" / "board", allow_mixed=True)
    for ext in ("csv", "md"):
        assert (tmp_path / "a" / f"board.{ext}").read_bytes() == (tmp_path / "b" / f"board.{ext}").read_bytes()
    text = (tmp_path / "a" / "board.csv").read_text()
    assert text.splitlines()[0] == ",".join(LEADERBOARD_COLUMNS)
    assert all(len(v.split(".")[1]) == 6 for line in text.splitlines()[1:] for v in line.split(",") if "." in v)


def test_leaderboard_main_prints_and_writes(tmp_path, runs, capsys):
    assert leaderboard_main([str(r) for r in runs] + ["--out", str(tmp_path / "lb"), "--allow-mixed"]) == 0
    out = capsys.readouterr().out
    assert out == (tmp_path / "lb.md").read_text()
    assert "| Rank |" in out and "pdm_closed" in out and "1/2" in out
    assert (tmp_path / "lb.csv").exists()


def test_leaderboard_main_errors_on_missing_metadata(tmp_path, runs, capsys):
    (runs[0] / "metadata.json").unlink()
    assert leaderboard_main([str(runs[0])]) == 2
    assert "metadata.json" in capsys.readouterr().err


def test_leaderboard_intervals_of_the_three_scores(runs):
    df = leaderboard(runs, allow_mixed=True)
    start = list(df.columns).index(INTERVAL_COLUMNS[0])
    assert list(df.columns[start:start + len(INTERVAL_COLUMNS)]) == list(INTERVAL_COLUMNS)
    human = df[df["agent"] == "human"].iloc[0]
    scenes = [scene("a", "highway", 0.8), scene("b", "merge", 0.9)]  # as the fixture's human run
    for token, per_scene in ((COMBINED_TOKEN, [s.score for s in scenes]),
                             (STAGE_ONE_TOKEN, [s.stage_one_score for s in scenes]),
                             (STAGE_TWO_TOKEN, [s.stage_two_score for s in scenes])):
        assert (human[f"{token}_low"], human[f"{token}_high"]) == pytest.approx(bootstrap_interval(per_scene))
        assert human[f"{token}_low"] <= human[token] <= human[f"{token}_high"]
    one_scene = df[df["split"] == "navtest"].iloc[0]
    assert one_scene[f"{COMBINED_TOKEN}_low"] == one_scene[f"{COMBINED_TOKEN}_high"]  # one scene: zero width


def test_leaderboard_markdown_shows_the_intervals(tmp_path, runs):
    df = write_leaderboard(runs, tmp_path / "board", allow_mixed=True)
    cells = table_cells((tmp_path / "board.md").read_text())
    pdm = next(row for row in cells if row[1] == "navtest-mini" and row[2] == "pdm_closed")
    entry = df[(df["split"] == "navtest-mini") & (df["agent"] == "pdm_closed")].iloc[0]
    for cell, token in zip(pdm[4:7], (COMBINED_TOKEN, STAGE_ONE_TOKEN, STAGE_TWO_TOKEN), strict=True):
        assert cell == f"{pct(entry[token])} [{pct(entry[token + '_low'])}, {pct(entry[token + '_high'])}]"
    assert pdm[7] == pct(entry["no_at_fault_collisions_stage_one"])  # the sub-metrics without
    note = "percentile bootstrap interval over the scenes (2000 resamples, seed 0)"
    assert note in (tmp_path / "board.md").read_text()
    # read back from the CSV, the intervals are numbers again
    back = read_leaderboard(tmp_path / "board.csv")
    assert back[list(INTERVAL_COLUMNS)].to_numpy(float) == pytest.approx(df[list(INTERVAL_COLUMNS)].to_numpy(float))


def test_leaderboard_intervals_agree_with_the_html_report(runs):
    from simdrive.report.html import _Run

    df = leaderboard(runs[:3])
    for run in runs[:3]:
        html_run = _Run(run)
        entry = df[df["agent"] == html_run.agent].iloc[0]
        low, high = bootstrap_interval(html_run.scene_scores)
        assert (entry[f"{COMBINED_TOKEN}_low"], entry[f"{COMBINED_TOKEN}_high"]) == (low, high)


def test_leaderboard_without_scene_files_leaves_the_stage_intervals_empty(tmp_path):
    run = write_run(tmp_path, "run", [scene("a", "highway", 0.8), scene("b", "merge", 0.9)], scene_files=False)
    write_leaderboard([run], tmp_path / "board")
    row = pd.read_csv(tmp_path / "board.csv", dtype=str, keep_default_na=False).iloc[0]
    assert row[f"{COMBINED_TOKEN}_low"] != "" and row[f"{COMBINED_TOKEN}_high"] != ""
    assert all(row[f"{token}_{end}"] == "" for token in (STAGE_ONE_TOKEN, STAGE_TWO_TOKEN) for end in ("low", "high"))
    stage_one = table_cells((tmp_path / "board.md").read_text())[0][5]
    assert "[" not in stage_one  # the bare value


# --- leaderboard --compare -------------------------------------------------------------------------


def compare_runs(root, a_scenes, b_scenes, **b_meta):
    return (write_run(root, "a", a_scenes, agent="pdm_closed"),
            write_run(root, "b", b_scenes, **{"agent": "human", **b_meta}))


def comparison_rows(markdown: str) -> dict[str, list[str]]:
    return {row[0]: row[1:] for row in table_cells(markdown)}


def test_compare_identical_runs_is_exactly_zero(tmp_path, mixed_scenes, capsys):
    a, b = compare_runs(tmp_path, mixed_scenes, mixed_scenes)
    assert leaderboard_main(["--compare", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "5 scenes paired; 0 only in A, 0 only in B" in out
    rows = comparison_rows(out)
    assert len(rows) == 21 and rows["EPDMS"][2:] == ["0.0", "[0.0, 0.0]", "5", "no significant difference"]
    assert rows["NC (stage one)"][4] == "4"  # a sub-metric pairs the scenes valid in both runs
    assert rows["EC (stage two)"][2:] == ["n/a", "n/a", "0", "n/a"]
    table = paired_comparison(a, b).table.dropna(subset=["difference"])
    assert (table["difference"] == 0).all() and (table["difference_low"] == 0).all()
    assert (table["difference_high"] == 0).all()


def test_compare_tells_the_better_run_and_pairs_by_token(tmp_path):
    better = [scene(t, "highway", q) for t, q in (("s1", 1.0), ("s2", 0.9), ("s3", 0.95), ("s4", 0.85), ("x", 1.0))]
    worse = [scene(t, "highway", q) for t, q in (("s4", 0.3), ("s3", 0.4), ("s2", 0.35), ("s1", 0.5), ("y", 0.0))]
    a, b = compare_runs(tmp_path, better, worse)
    comparison = paired_comparison(a, b)
    assert (comparison.paired, comparison.only_a, comparison.only_b) == (4, 1, 1)
    row = comparison.table.set_index("metric").loc[COMBINED_TOKEN]
    a_scores = [s.score for s in better[:4]]
    b_scores = [next(s.score for s in worse if s.token == t) for t in ("s1", "s2", "s3", "s4")]  # by token, not row
    assert (row["difference"], row["difference_low"], row["difference_high"]) == paired_difference(a_scores, b_scores)
    assert row["a"] == pytest.approx(np.mean(a_scores)) and row["b"] == pytest.approx(np.mean(b_scores))
    assert row["verdict"] == "A better" and row["scenes"] == 4
    swapped = paired_comparison(b, a).table.set_index("metric").loc[COMBINED_TOKEN]
    assert swapped["verdict"] == "B better" and swapped["difference"] == pytest.approx(-row["difference"])


def test_compare_writes_csv_and_markdown(tmp_path, mixed_scenes, capsys):
    a, b = compare_runs(tmp_path, mixed_scenes, mixed_scenes[:3])
    assert leaderboard_main(["--compare", str(a), str(b), "--out", str(tmp_path / "out" / "cmp")]) == 0
    out = capsys.readouterr().out
    assert out == (tmp_path / "out" / "cmp.md").read_text()
    assert "3 scenes paired; 2 only in A, 0 only in B" in out
    table = pd.read_csv(tmp_path / "out" / "cmp.csv")
    assert list(table.columns) == ["metric", "a", "b", "difference", "difference_low", "difference_high", "scenes",
                                   "verdict"]
    assert table["metric"].iloc[0] == COMBINED_TOKEN and len(table) == 21


@pytest.mark.parametrize("meta, what", [
    ({"split": "navtest"}, "different splits (navtest-mini and navtest)"),
    ({"protocol": "closed-loop"}, "different protocols (two-stage and closed-loop)"),
    ({"human_filter": False}, "different human filters (True and False)"),
])
def test_compare_refuses_runs_of_different_splits_or_protocols(tmp_path, mixed_scenes, capsys, meta, what):
    a, b = compare_runs(tmp_path, mixed_scenes, mixed_scenes, **meta)
    assert leaderboard_main(["--compare", str(a), str(b)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert captured.out == "" and len(err) == 1 and what in err[0] and str(a) in err[0] and str(b) in err[0]


def test_compare_refuses_runs_without_a_common_scene(tmp_path, capsys):
    a, b = compare_runs(tmp_path, [scene("a1", "highway")], [scene("b1", "highway")])
    assert leaderboard_main(["--compare", str(a), str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "share no scenes" in err[0] and str(a) in err[0] and str(b) in err[0]
    assert leaderboard_main(["--compare", str(a), str(tmp_path / "nowhere")]) == 2
    assert "no report.csv" in capsys.readouterr().err


def test_compare_takes_exactly_two_runs_and_nothing_else(tmp_path, mixed_scenes, capsys):
    a, b = compare_runs(tmp_path, mixed_scenes, mixed_scenes)
    for argv in (["--compare", str(a)], ["--compare", str(a), str(b), str(a)], []):
        with pytest.raises(SystemExit) as exc:
            leaderboard_main(argv)
        assert exc.value.code == 2
    assert "--compare takes exactly its two runs" in capsys.readouterr().err


# --- regress ---------------------------------------------------------------------------------------


def test_regress_catches_a_planted_drop(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "base", allow_mixed=True)
    board = pd.read_csv(tmp_path / "base.csv")
    row = (board["agent"] == "human") & (board["split"] == "navtest-mini")
    board.loc[row, "ego_progress_stage_one"] -= 0.05
    board.to_csv(tmp_path / "cand.csv", index=False)
    code = regress_main(["--baseline", str(tmp_path / "base.csv"), "--candidate", str(tmp_path / "cand.csv"),
                         "--tolerance", "0.01"])
    out = capsys.readouterr().out
    assert code != 0
    diff_lines = [line for line in out.splitlines() if "ego_progress_stage_one" in line]
    assert len(diff_lines) == 1
    assert "human" in diff_lines[0] and "navtest-mini" in diff_lines[0] and "-0.050000" in diff_lines[0]
    # the same drop passes a wider tolerance
    assert regress_main(["--baseline", str(tmp_path / "base.csv"), "--candidate", str(tmp_path / "cand.csv"),
                         "--tolerance", "0.06"]) == 0
    assert capsys.readouterr().out.startswith("OK:")


def test_regress_fails_when_a_score_is_missing_from_either_side(tmp_path, runs, capsys):
    """A baseline without the EPDMS columns used to pass whatever the candidate's EPDMS did (0.72 -> 0.90)."""
    write_leaderboard(runs, tmp_path / "full", allow_mixed=True)
    board = pd.read_csv(tmp_path / "full.csv")
    board.drop(columns=["extended_pdm_score_combined"]).to_csv(tmp_path / "base.csv", index=False)
    board["extended_pdm_score_combined"] += 0.18
    board.to_csv(tmp_path / "cand.csv", index=False)
    assert regress_main(["--baseline", str(tmp_path / "base.csv"), "--candidate", str(tmp_path / "cand.csv")]) == 1
    out = capsys.readouterr().out
    assert "extended_pdm_score_combined" in out and "missing in baseline" in out
    assert regress_main(["--baseline", str(tmp_path / "full.csv"), "--candidate", str(tmp_path / "base.csv")]) == 1
    assert "missing column" in capsys.readouterr().out


def test_regress_refuses_an_unknown_column(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "base", allow_mixed=True)
    board = pd.read_csv(tmp_path / "base.csv").rename(columns={"ego_progress_stage_one": "ego_progres_stage_one"})
    board.to_csv(tmp_path / "cand.csv", index=False)
    assert regress_main(["--baseline", str(tmp_path / "base.csv"), "--candidate", str(tmp_path / "cand.csv")]) == 2
    err = capsys.readouterr().err
    assert "cand.csv: unknown column 'ego_progres_stage_one'" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("content", "message"), [
    (b"", "empty file"), (b"\x89PNG\r\n\x1a\n\xff\xfe\x00binary", "not a text file")])
def test_regress_names_an_empty_or_binary_file(tmp_path, runs, capsys, content, message):
    write_leaderboard(runs, tmp_path / "base", allow_mixed=True)
    bad = tmp_path / "bad.csv"
    bad.write_bytes(content)
    for argv in (["--baseline", str(bad), "--candidate", str(tmp_path / "base.csv")],
                 ["--baseline", str(tmp_path / "base.csv"), "--candidate", str(bad)]):
        assert regress_main(argv) == 2
        err = capsys.readouterr().err.strip()
        expected = f"{bad}: {message} (a leaderboard CSV or a run's report.csv was expected)"
        assert err == f"simdrive regress: error: {expected}"


def test_regress_passes_within_tolerance(tmp_path, runs, capsys):
    base = leaderboard(runs, allow_mixed=True)
    cand = base.copy()
    cand["extended_pdm_score_combined"] += 0.009
    assert compare(base, cand, 0.01) == []
    cand["extended_pdm_score_combined"] = base["extended_pdm_score_combined"] + 0.01  # at the bound: passes
    assert compare(base, cand, 0.01) == []
    cand["extended_pdm_score_combined"] = base["extended_pdm_score_combined"] - 0.0101
    diffs = compare(base, cand, 0.01)
    assert len(diffs) == len(base) and {d.metric for d in diffs} == {"extended_pdm_score_combined"}
    assert all(d.delta == pytest.approx(-0.0101) for d in diffs)


def test_regress_reports_a_missing_agent(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "base", allow_mixed=True)
    write_leaderboard([r for r in runs if r.name != "human"], tmp_path / "cand", allow_mixed=True)
    code = regress_main(["--baseline", str(tmp_path / "base.csv"), "--candidate", str(tmp_path / "cand.csv")])
    out = capsys.readouterr().out
    assert code == 1
    missing = [line for line in out.splitlines() if "missing" in line and "human" in line]
    assert missing and "navtest-mini" in missing[0]
    diffs = compare(read_leaderboard(tmp_path / "base.csv"), read_leaderboard(tmp_path / "cand.csv"))
    assert [(d.agent, d.split, d.reason) for d in diffs] == [("human", "navtest-mini", "missing")]
    # extra entries in the candidate are not a failure
    assert regress_main(["--baseline", str(tmp_path / "cand.csv"), "--candidate", str(tmp_path / "base.csv")]) == 0


def test_nan_equals_nan_but_not_a_number(runs):
    base = leaderboard(runs, allow_mixed=True)
    assert base["two_frame_extended_comfort_stage_two"].isna().all()
    assert compare(base, base.copy(), 0.0) == []
    cand = base.copy()
    cand.loc[0, "two_frame_extended_comfort_stage_two"] = 0.5
    diffs = compare(base, cand, 0.01)
    assert [(d.agent, d.split, d.metric, d.reason) for d in diffs] == [
        (base.loc[0, "agent"], base.loc[0, "split"], "two_frame_extended_comfort_stage_two", "nan")
    ]


def test_regress_flags_changed_scene_counts(runs):
    base = leaderboard(runs, allow_mixed=True)
    cand = base.copy()
    cand.loc[2, "valid_scenes"] = cand.loc[2, "valid_scenes"] - 1
    diffs = compare(base, cand, 0.01)
    assert [(d.metric, d.reason, d.delta) for d in diffs] == [("valid_scenes", "count", -1)]


def test_leaderboard_csv_round_trips_into_regress(tmp_path, runs, capsys):
    df = write_leaderboard(runs, tmp_path / "board", allow_mixed=True)
    assert compare(df, read_leaderboard(tmp_path / "board.csv"), 0.0) == []
    assert regress_main(["--baseline", str(tmp_path / "board.csv"), "--candidate", str(tmp_path / "board.csv"),
                         "--tolerance", "0"]) == 0
    assert capsys.readouterr().out.startswith("OK: 5 entries, 105 values within tolerance 0")
    # a run's report.csv (metadata.json beside it) against the leaderboard, both ways
    report = runs[1] / "report.csv"
    assert regress_main(["--baseline", str(report), "--candidate", str(tmp_path / "board.csv"),
                         "--tolerance", "0"]) == 0
    assert regress_main(["--baseline", str(tmp_path / "board.csv"), "--candidate", str(report)]) == 1
    assert "missing" in capsys.readouterr().out  # the candidate holds only pdm_closed / navtest-mini
    one = load_scores(report)
    assert list(zip(one["agent"], one["split"], one["protocol"], strict=True)) == [
        ("pdm_closed", "navtest-mini", "two-stage")
    ]


def test_regress_reads_leaderboards_with_and_without_interval_columns(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "new", allow_mixed=True)
    pd.read_csv(tmp_path / "new.csv").drop(columns=list(INTERVAL_COLUMNS)).to_csv(tmp_path / "old.csv", index=False)
    for baseline, candidate in (("old", "new"), ("new", "old"), ("new", "new")):
        assert regress_main(["--baseline", str(tmp_path / f"{baseline}.csv"),
                             "--candidate", str(tmp_path / f"{candidate}.csv"), "--tolerance", "0"]) == 0
        assert capsys.readouterr().out.startswith("OK: 5 entries, 105 values")  # the intervals are not compared
    # a baseline of before the intervals still reads, and prints without brackets
    baseline = read_leaderboard(tmp_path / "old.csv")
    assert "[" not in table_cells(to_markdown(baseline))[0][4]


def test_regress_report_against_report_detects_drop(tmp_path):
    base = write_run(tmp_path, "base", [scene("a", "highway", 1.0), scene("b", "merge", 0.9)], agent="pdm_closed")
    cand = write_run(tmp_path, "cand", [scene("a", "highway", 1.0), bad("b", "merge")], agent="pdm_closed")
    diffs = compare(load_scores(base / "report.csv"), load_scores(cand / "report.csv"), 0.01)
    metrics = {d.metric for d in diffs}
    assert {"extended_pdm_score_combined", "valid_scenes"} <= metrics
    assert all(d.agent == "pdm_closed" and d.split == "navtest-mini" for d in diffs)


def test_regress_rejects_bad_input(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "board", allow_mixed=True)
    with pytest.raises(SystemExit) as exc:
        regress_main(["--baseline", str(tmp_path / "board.csv"), "--candidate", str(tmp_path / "board.csv"),
                      "--tolerance", "-1"])
    assert exc.value.code == 2
    assert regress_main(["--baseline", str(tmp_path / "nope.csv"), "--candidate", str(tmp_path / "board.csv")]) == 2
    assert "nope.csv" in capsys.readouterr().err


def test_regress_rejects_a_baseline_that_compares_nothing(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "board", allow_mixed=True)
    board = tmp_path / "board.csv"
    header_only = tmp_path / "header_only.csv"
    header_only.write_text(board.read_text(encoding="utf-8").splitlines()[0] + "\n", encoding="utf-8")
    keys_only = tmp_path / "keys_only.csv"
    pd.read_csv(board)[["rank", "split", "agent", "protocol", "human_filter"]].to_csv(keys_only, index=False)
    for baseline, missing in ((header_only, "no entries"), (keys_only, "no score columns")):
        assert regress_main(["--baseline", str(baseline), "--candidate", str(board)]) == 2
        captured = capsys.readouterr()
        assert "OK" not in captured.out
        err = captured.err.strip().splitlines()
        assert len(err) == 1 and str(baseline) in err[0] and missing in err[0], err


def test_regress_reports_a_malformed_cell(tmp_path, runs, capsys):
    write_leaderboard(runs, tmp_path / "board", allow_mixed=True)
    board = pd.read_csv(tmp_path / "board.csv", dtype=str, keep_default_na=False)
    row = board.index[board["agent"] == "human"][0]
    for column in ("extended_pdm_score_combined", "valid_scenes"):
        bad_board = board.copy()
        bad_board.loc[row, column] = "abc"
        bad_board.to_csv(tmp_path / "bad.csv", index=False)
        for args in (["--baseline", str(tmp_path / "board.csv"), "--candidate", str(tmp_path / "bad.csv")],
                     ["--baseline", str(tmp_path / "bad.csv"), "--candidate", str(tmp_path / "board.csv")]):
            assert regress_main(args) == 2
            captured = capsys.readouterr()
            err = captured.err.strip().splitlines()
            assert captured.out == "" and len(err) == 1, captured
            for part in (str(tmp_path / "bad.csv"), "malformed", "'abc'", column, "agent=human",
                         "split=navtest-mini"):
                assert part in err[0], (part, err[0])
    # 'nan' (the csv module's NaN) and empty cells stay NaN, not malformed
    nan_board = board.copy()
    nan_board.loc[row, "two_frame_extended_comfort_stage_two"] = "nan"
    nan_board.to_csv(tmp_path / "nan.csv", index=False)
    assert regress_main(["--baseline", str(tmp_path / "board.csv"), "--candidate", str(tmp_path / "nan.csv")]) == 0


def test_regress_reports_a_malformed_report_cell(tmp_path, capsys):
    base = write_run(tmp_path, "base", [scene("a", "highway", 1.0)], agent="pdm_closed")
    cand = write_run(tmp_path, "cand", [scene("a", "highway", 1.0)], agent="pdm_closed")
    report = pd.read_csv(cand / "report.csv", dtype=str, keep_default_na=False)
    report.loc[report["token"] == COMBINED_TOKEN, "score"] = "abc"
    report.to_csv(cand / "report.csv", index=False)
    assert regress_main(["--baseline", str(base / "report.csv"), "--candidate", str(cand / "report.csv")]) == 2
    err = capsys.readouterr().err
    for part in (str(cand / "report.csv"), "malformed", "'abc'", "score", f"token={COMBINED_TOKEN}"):
        assert part in err, (part, err)


def test_regress_only_candidate_checks_the_entries_the_candidate_has(tmp_path, capsys):
    runs = {}
    for agent, quality in (("cv", 0.8), ("pdm", 0.9)):
        runs[agent] = write_run(tmp_path, agent, [scene("a-1", "highway", quality, agent=agent)], agent=agent)
    write_leaderboard(list(runs.values()), tmp_path / "baseline")
    write_leaderboard([runs["cv"]], tmp_path / "partial")
    arguments = ["--baseline", str(tmp_path / "baseline.csv"), "--candidate", str(tmp_path / "partial.csv")]
    assert regress_main(arguments) == 1  # pdm is missing
    assert regress_main([*arguments, "--only-candidate"]) == 0
    assert "OK: 1 entry" in capsys.readouterr().out
    other = write_run(tmp_path, "other", [scene("a-1", "highway", 0.9, agent="other")], agent="other")
    write_leaderboard([other], tmp_path / "unrelated")
    assert regress_main(["--baseline", str(tmp_path / "baseline.csv"), "--candidate", str(tmp_path / "unrelated.csv"),
                         "--only-candidate"]) == 2
    assert "none of its entries is in the baseline" in capsys.readouterr().err


def test_closed_loop_rows_carry_the_episode_summary_and_two_stage_rows_leave_it_empty(tmp_path):
    def driven(token, episode, completion, at_fault):
        result = scene(token, "highway")
        return dataclasses.replace(result, extra={**result.extra, "episode_score": episode,
                                                  "route_completion": completion, "at_fault_collision_s": at_fault})

    closed = write_run(tmp_path, "closed", [driven("a", 0.5, 0.8, ""), driven("b", 1.0, 1.0, 3.5),
                                            bad("c", "merge")], protocol="closed-loop-long")
    two_stage = write_run(tmp_path, "two", [scene("a", "highway"), scene("b", "highway")], agent="pdm")
    df = leaderboard([closed, two_stage], allow_mixed=True)
    row = df[df["protocol"] == "closed-loop-long"].iloc[0]
    assert row["episode_score"] == pytest.approx(0.5)  # (0.5 + 1.0 + 0) / 3: the invalid scene counts 0
    assert row["route_completion"] == pytest.approx(0.6)
    assert row["at_fault_collision_rate"] == pytest.approx(2 / 3)  # b collided, c is invalid
    assert row["episode_score_low"] <= row["episode_score"] <= row["episode_score_high"]
    assert df[df["protocol"] == "two-stage"][list(EPISODE_COLUMNS)].isna().all().all()
    text = to_markdown(df)
    header = [cell.strip() for cell in text.splitlines()[0].strip("|").split("|")]
    assert header[-3:] == ["Episode", "Route", "Collided"]
    assert "Episode" not in to_markdown(leaderboard([two_stage]))  # no closed-loop row, no such columns
