"""Curated splits, as NAVSIM made navtest: screen a pool of candidate scenes with the stage-one protocol, drop
those a trivial agent already drives well and those the human reference fails, and write a split file that
names every kept seed, the filter, its thresholds and the code that chose them.

    simdrive curate navtest --out scenarios/splits/navtest.toml      # recipe: scenarios/curation/navtest.toml

A recipe may screen with the long closed loop instead (`protocol = "closed-loop-long"` in its `[filter]`): each
agent drives the scene itself for 16 s and a scene's score is that drive's EPDMS, for families whose manoeuvre
comes after stage one's 4 s (navlong).

The screening runs are ordinary evaluations (`<work>/<agent>/`, resumable; the scene cache is the protocol's,
shared with every other split), and `<work>/screen.csv` gives each candidate's scores and verdict.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

from simdrive.eval.settings import EvalSettings, code_version
from simdrive.scenarios import CurationRecipe, load_recipe, make_token, split_scenes

log = logging.getLogger(__name__)
HUMAN_AGENT, REFERENCE_AGENT = "human", "pdm_closed"


@dataclass(frozen=True)
class Candidate:
    token: str
    family: str
    seed: int
    scores: dict[str, float]  # agent -> the screening protocol's EPDMS (absent: the scene was dropped by the cache)
    verdict: str  # "kept", "passed" (beyond the family's quota), or why it was left out


def screening_agents(recipe: CurationRecipe) -> list[str]:
    agents = [recipe.filter.trivial_agent, HUMAN_AGENT]
    return agents + [REFERENCE_AGENT] if recipe.filter.reference_min > 0 else agents


def verdict(scores: dict[str, float], recipe: CurationRecipe, dropped: str = "") -> str:
    """Why a screened scene is left out, or "" if it passes the recipe's filter."""
    rule = recipe.filter
    if dropped:
        return f"dropped by the scene cache: {dropped}"
    if scores[rule.trivial_agent] > rule.trivial_max:
        return f"trivial: {rule.trivial_agent} scores {scores[rule.trivial_agent]:.3f} > {rule.trivial_max}"
    if scores[HUMAN_AGENT] < rule.human_min:
        return f"the human fails: {scores[HUMAN_AGENT]:.3f} < {rule.human_min}"
    if rule.reference_min > 0 and scores[REFERENCE_AGENT] < rule.reference_min:
        return f"{REFERENCE_AGENT} fails: {scores[REFERENCE_AGENT]:.3f} < {rule.reference_min}"
    return ""


def select(candidates_by_family: dict[str, list[tuple[int, dict[str, float], str]]], recipe: CurationRecipe
           ) -> list[Candidate]:
    """Per pool entry, in seed order: the first `keep` seeds that pass are kept. (family -> [(seed, scores,
    dropped reason)])."""
    chosen = []
    for entry in recipe.pool:
        kept = 0
        for seed, scores, dropped in candidates_by_family[entry.family]:
            why = verdict(scores, recipe, dropped)
            if not why:
                why, kept = ("kept", kept + 1) if kept < entry.keep else ("passed", kept)
            chosen.append(Candidate(make_token(entry.family, seed), entry.family, seed, scores, why))
    return chosen


def _pool_split(recipe: CurationRecipe, path: Path) -> None:
    lines = [f'name = "{recipe.name}-pool"', f'description = "the candidates screened for {recipe.name}"', ""]
    for entry in recipe.pool:
        lines += ["[[scenes]]", f'family = "{entry.family}"', f"first_seed = {entry.first_seed}",
                  f"count = {entry.count}", ""]
    path.write_text("\n".join(lines))


def _screening_scores(run: Path, protocol: str = "stage-one") -> tuple[dict[str, float], dict[str, str]]:
    """token -> the screening protocol's EPDMS (0 for an invalid scene), token -> why the cache dropped it. Stage
    one: the scene's stage-one score; the long closed loop: its score (the drive's windows, length-weighted)."""
    key = "stage_one_score" if protocol == "stage-one" else "score"
    scores = {}
    for path in sorted((run / "scenes").glob("*.json")):
        payload = json.loads(path.read_text())
        if "dropped" not in payload:
            scores[payload["token"]] = float(payload[key]) if payload["valid"] else 0.0
    dropped = {entry["token"]: entry["reason"] for entry in json.loads((run / "metadata.json").read_text())
               ["dropped_scenes"]}
    return scores, dropped


def _quote(text: str) -> str:
    return json.dumps(text)  # a TOML basic string is a JSON string for the text we write


def _screened_by(rule, settings: EvalSettings) -> str:
    """The filter text's opening: which protocol screened, and how."""
    if rule.protocol == "stage-one":
        return "stage-one EPDMS (protocol stage-one, human filter on)"
    return (f"closed-loop-long EPDMS (protocol closed-loop-long: each agent drives the scene itself for "
            f"{settings.drive_seconds:g} s from the human's state at t = 0, replanning every "
            f"{settings.replan_interval:g} s, the human its own log tracked; scored in 4 s windows, 0 if invalid)")


def split_text(recipe: CurationRecipe, recipe_label: str, chosen: list[Candidate], screened: int, commit: str,
               settings: EvalSettings | None = None) -> str:
    """The split file: every kept seed listed, then how they were chosen (`settings`: the screening's, for the
    long closed loop's drive length; default EvalSettings())."""
    rule = recipe.filter
    kept = [c for c in chosen if c.verdict == "kept"]
    if recipe.subset_of:
        words = f"the first seeds of each family in split {recipe.subset_of!r} (already curated)"
        thresholds = {}
    else:
        words = (f"{_screened_by(rule, settings or EvalSettings())}: keep a scene if {rule.trivial_agent} "
                 f"scores at most trivial_max (not trivial) and the human at least human_min (solvable)"
                 + (f" and {REFERENCE_AGENT} at least reference_min" if rule.reference_min > 0 else "")
                 + "; per family, the first `keep` seeds in seed order that pass")
        thresholds = {"trivial_max": rule.trivial_max, "human_min": rule.human_min}
        if rule.reference_min > 0:
            thresholds["reference_min"] = rule.reference_min
    lines = [f"# written by `simdrive curate {recipe_label}`: do not edit by hand, rerun it",
             f"name = {_quote(recipe.name)}", f"description = {_quote(recipe.description)}", ""]
    for entry in recipe.pool:
        seeds = [c.seed for c in kept if c.family == entry.family]
        if seeds:
            lines += ["[[scenes]]", f"family = {_quote(entry.family)}",
                      "seeds = [" + ", ".join(str(seed) for seed in seeds) + "]", ""]
    lines += ["[curation]", f"recipe = {_quote(recipe_label)}", f"filter = {_quote(words)}",
              "thresholds = {" + ", ".join(f"{key} = {value}" for key, value in thresholds.items()) + "}",
              f"screened = {screened}", f"kept = {len(kept)}", f"code_version = {_quote(code_version())}",
              f"commit = {_quote(commit)}"]
    if recipe.subset_of:
        lines.append(f"subset_of = {_quote(recipe.subset_of)}")
    return "\n".join(lines) + "\n"


def write_screen(path: Path, chosen: list[Candidate], agents: list[str], protocol: str = "stage-one") -> None:
    """Each candidate's scores (columns `<protocol>_<agent>`, e.g. stage_one_human) and its verdict."""
    prefix = protocol.replace("-", "_")
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(["token", "family", "seed", *(f"{prefix}_{agent}" for agent in agents), "verdict"])
        for c in chosen:
            scores = (f"{c.scores[agent]:.6f}" if agent in c.scores else "" for agent in agents)
            writer.writerow([c.token, c.family, c.seed, *scores, c.verdict])


def curate(recipe_name: str, out: str | Path | None = None, work: str | Path | None = None, workers: int = 1,
           cache_root: str = "cache", settings: EvalSettings | None = None, backend: str = "local",
           ray_address: str | None = None) -> tuple[Path, list[Candidate]]:
    """Make the split of `recipe_name` (a recipe's name or path); returns the split file and every candidate."""
    from simdrive.eval.runner import _git_commit, run_eval

    recipe = load_recipe(recipe_name)
    work = Path(work or Path("runs") / "curate" / recipe.name)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(out or work / f"{recipe.name}.toml")
    label = str(recipe_name)  # how the split file says it was made: the name or the path given
    if recipe.subset_of:  # already curated: the first seeds of each family
        parent, agents = split_scenes(recipe.subset_of), []
        chosen = []
        for entry in recipe.pool:
            seeds = [ref.seed for ref in parent if ref.family == entry.family]
            chosen += [Candidate(make_token(entry.family, seed), entry.family, seed, {},
                                 "kept" if index < entry.keep else "passed") for index, seed in enumerate(seeds)]
        screened = len(chosen)
    else:
        settings = dataclasses.replace(settings or EvalSettings(), protocol=recipe.filter.protocol, human_filter=True)
        pool = work / "pool.toml"
        _pool_split(recipe, pool)
        agents = screening_agents(recipe)
        scores: dict[str, dict[str, float]] = {}
        dropped: dict[str, str] = {}
        for agent in agents:
            run = work / agent
            run_eval(agent, str(pool), settings, out=run, workers=workers, backend=backend, resume=True,
                     cache_root=cache_root, ray_address=ray_address)
            found, gone = _screening_scores(run, recipe.filter.protocol)
            for token, value in found.items():
                scores.setdefault(token, {})[agent] = value
            dropped.update(gone)
        candidates = {entry.family: [(seed, scores.get(make_token(entry.family, seed), {}),
                                      dropped.get(make_token(entry.family, seed), ""))
                                     for seed in entry.seeds()] for entry in recipe.pool}
        chosen = select(candidates, recipe)
        screened = sum(entry.count for entry in recipe.pool)
    write_screen(work / "screen.csv", chosen, agents, recipe.filter.protocol)
    for entry in recipe.pool:
        kept = sum(c.family == entry.family and c.verdict == "kept" for c in chosen)
        if kept < entry.keep:
            log.warning("%s: %s keeps %d of the %d scenes asked for: its pool ran dry", recipe.name, entry.family,
                        kept, entry.keep)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(split_text(recipe, label, chosen, screened, _git_commit(), settings))
    return out, chosen
