"""`simdrive curate`: the filter on hand-made scores, and a small pool screened end to end."""

import csv
import json
from pathlib import Path

import pytest
from simdrive.scenarios import load_recipe, load_split, split_scenes
from simdrive.scenarios.schema import CurationRecipe

from simdrive.eval.curate import Candidate, _screening_scores, curate, select, split_text, verdict

ROOT = Path(__file__).resolve().parents[1]

RECIPE = CurationRecipe.model_validate({
    "name": "r", "description": "d", "filter": {"trivial_max": 0.8, "human_min": 0.8},
    "pool": [{"family": "merge", "first_seed": 10, "count": 5, "keep": 2},
             {"family": "exit", "first_seed": 20, "count": 2, "keep": 2}]})


def _scores(cv, human, pdm=1.0):
    return {"constant_velocity": cv, "human": human, "pdm_closed": pdm}


@pytest.mark.parametrize("scores, dropped, says", [
    (_scores(0.8, 0.8), "", ""),  # both thresholds are inclusive
    (_scores(0.81, 1.0), "", "trivial"),
    (_scores(0.0, 0.79), "", "human fails"),
    (_scores(0.0, 1.0, pdm=0.0), "", ""),  # PDM-Closed is not screened unless reference_min > 0
    (_scores(0.0, 1.0), "3 valid stage-two start-point pairs (< 5)", "dropped"),
])
def test_the_filter_keeps_non_trivial_scenes_the_human_solves(scores, dropped, says):
    why = verdict(scores, RECIPE, dropped)
    assert (says in why) if says else why == ""


def test_reference_min_screens_pdm_closed():
    strict = RECIPE.model_copy(update={"filter": RECIPE.filter.model_copy(update={"reference_min": 0.5})})
    assert "pdm_closed fails" in verdict(_scores(0.0, 1.0, pdm=0.4), strict)
    assert verdict(_scores(0.0, 1.0, pdm=0.5), strict) == ""


def test_the_first_passing_seeds_are_kept_in_seed_order():
    merge = [(10, _scores(0.9, 1.0), ""), (11, _scores(0.0, 1.0), ""), (12, _scores(0.5, 0.5), ""),
             (13, _scores(0.1, 0.9), ""), (14, _scores(0.0, 1.0), "")]
    exit_ = [(20, _scores(1.0, 1.0), ""), (21, _scores(0.2, 1.0), "")]
    chosen = select({"merge": merge, "exit": exit_}, RECIPE)
    assert [(c.seed, c.verdict.split(":")[0]) for c in chosen] == [
        (10, "trivial"), (11, "kept"), (12, "the human fails"), (13, "kept"), (14, "passed"), (20, "trivial"),
        (21, "kept")]
    text = split_text(RECIPE, "r", chosen, screened=7, commit="abc")
    assert "seeds = [11, 13]" in text and "seeds = [21]" in text
    assert "kept = 3" in text and "screened = 7" in text and "trivial_max = 0.8" in text


def test_a_small_pool_is_screened_end_to_end(tmp_path):
    recipe = tmp_path / "small.toml"
    recipe.write_text('name = "small"\ndescription = "two families"\n[filter]\ntrivial_max = 0.8\nhuman_min = 0.5\n'
                      '[[pool]]\nfamily = "highway_sparse"\nfirst_seed = 1000\ncount = 3\nkeep = 1\n'
                      '[[pool]]\nfamily = "merge"\nfirst_seed = 1000\ncount = 2\nkeep = 2\n')
    work, cache = tmp_path / "work", str(tmp_path / "cache")
    out, chosen = curate(str(recipe), work=work, cache_root=cache)
    with (work / "screen.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert [row["token"] for row in rows] == [
        "highway_sparse-001000", "highway_sparse-001001", "highway_sparse-001002", "merge-001000", "merge-001001"]
    for row in rows:  # each verdict follows from the scores the screening runs wrote
        cv, human = float(row["stage_one_constant_velocity"]), float(row["stage_one_human"])
        assert (row["verdict"] in ("kept", "passed")) == (cv <= 0.8 and human >= 0.5)
    split = load_split(str(out))
    kept = {row["token"] for row in rows if row["verdict"] == "kept"}
    assert {s.token for s in split_scenes(str(out))} == kept
    assert split.curation.kept == len(kept) and split.curation.screened == 5
    assert split.curation.thresholds == {"trivial_max": 0.8, "human_min": 0.5}
    first = out.read_bytes()
    again, _ = curate(str(recipe), work=work, cache_root=cache)  # resumed: nothing redone, the same file
    assert again.read_bytes() == first


def test_a_subset_recipe_takes_the_first_seeds_of_its_parent(tmp_path):
    parent = tmp_path / "parent.toml"
    parent.write_text('name = "parent"\ndescription = ""\n[[scenes]]\nfamily = "merge"\nseeds = [7, 3, 9]\n')
    recipe = tmp_path / "child.toml"
    recipe.write_text(f'name = "child"\ndescription = ""\nsubset_of = "{parent}"\n[[pool]]\nfamily = "merge"\n'
                      'keep = 2\n')
    out, _ = curate(str(recipe), work=tmp_path / "work")
    assert [s.seed for s in split_scenes(str(out))] == [7, 3]
    assert load_split(str(out)).curation.subset_of == str(parent)
    assert load_recipe(str(recipe)).subset_of == str(parent)


def test_a_recipe_screens_with_stage_one_unless_its_filter_names_the_long_closed_loop(tmp_path):
    assert RECIPE.filter.protocol == "stage-one"  # the default: the shipped stage-one recipes do not say it
    assert all(load_recipe(name).filter.protocol == "stage-one" for name in ("navtest", "navhard", "navholdout"))
    assert load_recipe("navlong").filter.protocol == "closed-loop-long"
    path = tmp_path / "long.toml"
    path.write_text('name = "long"\ndescription = ""\n[filter]\nprotocol = "closed-loop-long"\n'
                    '[[pool]]\nfamily = "exit"\nfirst_seed = 10\ncount = 2\nkeep = 1\n')
    assert load_recipe(str(path)).filter.protocol == "closed-loop-long"


def _fake_run(run, scores: dict[str, tuple[float, float, bool]], dropped=()):
    """A hand-made run folder as run_eval writes it: token -> (stage_one_score, score, valid)."""
    (run / "scenes").mkdir(parents=True)
    for token, (stage_one, score, valid) in scores.items():
        (run / "scenes" / f"{token}.json").write_text(json.dumps(
            {"token": token, "valid": valid, "stage_one_score": stage_one, "score": score}))
    for token in dropped:
        (run / "scenes" / f"{token}.json").write_text(json.dumps({"token": token, "dropped": "too few"}))
    (run / "metadata.json").write_text(json.dumps(
        {"dropped_scenes": [{"token": token, "reason": "too few"} for token in dropped]}))


def test_the_long_closed_loop_screens_with_the_drives_score(tmp_path):
    _fake_run(tmp_path, {"exit-000010": (0.9, 0.3, True), "exit-000011": (0.9, 0.7, False)}, ["exit-000012"])
    scores, dropped = _screening_scores(tmp_path, "closed-loop-long")
    assert scores == {"exit-000010": 0.3, "exit-000011": 0.0}  # the drive's EPDMS; 0 where invalid
    assert dropped == {"exit-000012": "too few"}
    assert _screening_scores(tmp_path, "stage-one")[0] == {"exit-000010": 0.9, "exit-000011": 0.0}


def test_a_closed_loop_recipe_is_screened_and_written_with_its_protocol(tmp_path, monkeypatch):
    """curate() end to end over hand-made screening runs: the runs are asked for the long closed loop, the
    verdicts follow the drives' scores (not stage one's), and the split file and screen.csv say so."""
    import simdrive.eval.runner as runner

    recipe = tmp_path / "long.toml"
    recipe.write_text('name = "long"\ndescription = "d"\n[filter]\nprotocol = "closed-loop-long"\ntrivial_max = 0.6\n'
                      'human_min = 0.8\n[[pool]]\nfamily = "exit"\nfirst_seed = 10\ncount = 3\nkeep = 2\n')
    # stage one would call every scene trivial for constant velocity; the 16 s drive does not
    runs = {"constant_velocity": {"exit-000010": (0.95, 0.5, True), "exit-000011": (0.95, 0.9, True),
                                  "exit-000012": (0.95, 0.25, True)},
            "human": {"exit-000010": (0.9, 0.85, True), "exit-000011": (0.9, 0.95, True),
                      "exit-000012": (0.9, 0.6, True)}}
    asked = []

    def fake_run_eval(agent, split, settings, out, **kwargs):
        asked.append((agent, settings.protocol))
        _fake_run(Path(out), runs[agent])

    monkeypatch.setattr(runner, "run_eval", fake_run_eval)
    monkeypatch.setattr(runner, "_git_commit", lambda: "abc")
    out, chosen = curate(str(recipe), work=tmp_path / "work")
    assert asked == [("constant_velocity", "closed-loop-long"), ("human", "closed-loop-long")]
    assert [c.verdict.split(":")[0] for c in chosen] == ["kept", "trivial", "the human fails"]
    split = load_split(str(out))
    assert [s.seed for s in split_scenes(str(out))] == [10]
    assert split.curation.filter.startswith("closed-loop-long EPDMS (protocol closed-loop-long: each agent drives "
                                            "the scene itself for 16 s")
    assert split.curation.thresholds == {"trivial_max": 0.6, "human_min": 0.8}
    with (tmp_path / "work" / "screen.csv").open() as stream:
        header = next(csv.reader(stream))
    assert header == ["token", "family", "seed", "closed_loop_long_constant_velocity", "closed_loop_long_human",
                      "verdict"]


@pytest.mark.parametrize("name", ["navtest", "navhard", "navholdout", "navtest-mini", "navlong", "navfresh",
                                  "navholdout-long"])
def test_the_shipped_split_files_are_what_their_recipe_writes(name, monkeypatch):
    """split_text, fed the kept seeds a shipped split lists (and the code version and commit it records), writes
    that file byte for byte: the stage-one recipes' files did not change with the protocol key, and the long
    closed loop's file is what `simdrive curate navlong` writes."""
    import simdrive.eval.curate as curate_module

    path = ROOT / "scenarios" / "splits" / f"{name}.toml"
    split, recipe = load_split(name), load_recipe(name)
    monkeypatch.setattr(curate_module, "code_version", lambda: split.curation.code_version)
    chosen = [Candidate(s.token, s.family, s.seed, {}, "kept") for s in split_scenes(name)]
    text = split_text(recipe, name, chosen, split.curation.screened, split.curation.commit)
    assert text == path.read_text()
