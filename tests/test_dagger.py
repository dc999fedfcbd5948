"""DAgger for DiffVLA: the states a model reaches driving the closed loop itself, labelled by PDM-Closed, kept off
the held-out scenes, aggregated with the base data for stage 3, and recorded per round in the checkpoint."""

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from simdrive.agents.diffvla import checkpoint, dagger
from simdrive.agents.diffvla.dataset import (
    SOURCE_LABELS,
    SOURCES,
    DatasetError,
    DatasetUnion,
    DiffVLADataset,
    collect,
    collect_scene,
    held_out_scene,
    write_dataset,
)
from simdrive.agents.diffvla.train import train_diffvla, with_share, with_shares
from simdrive.scenarios import split_scenes

from simdrive.world import World
from tests.test_diffvla_train import TINY

SHIPPED = str(checkpoint.shipped("diffvla_gt"))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return collect("navtest-mini", tmp_path_factory.mktemp("base") / "mini", workers=1, limit=3)


@pytest.fixture(scope="module")
def round_one(base, tmp_path_factory):
    return dagger.collect_round(base, SHIPPED, tmp_path_factory.mktemp("dagger") / "round1",
                                dagger.Round(1, scenes=2, every=10), workers=1)


def test_a_round_drives_training_scenes_only_seeded_per_round(base):
    data = DiffVLADataset(base)
    _, val = data.held_out(dagger.HELD_OUT, seed=0)
    held = set(data.scene_index[val].tolist())
    first = dagger.round_scenes(data, dagger.Round(1, scenes=2))
    assert len(first) == 2 and not held & set(first)
    assert first == dagger.round_scenes(data, dagger.Round(1, scenes=2))
    many = [tuple(dagger.round_scenes(data, dagger.Round(k, scenes=1))) for k in range(1, 9)]
    assert len(set(many)) > 1  # another round, another draw


def test_the_first_sample_is_the_human_start_labelled_by_pdm_closed_later_ones_the_models_own(base, round_one):
    data = DiffVLADataset(round_one)
    assert set(data.sources.tolist()) == {SOURCES.index("dagger")}
    assert data.meta["label_sources"] == {"dagger": {"samples": len(data), "labels": SOURCE_LABELS["dagger"]}}
    assert data.meta["dagger"]["driver_sha256"] == dagger.file_digest(SHIPPED)
    token = data.tokens[0]
    scene = next(s for s in split_scenes("navtest-mini") if s.token == token)
    rows = np.flatnonzero(np.asarray(data.tokens) == token)
    steps = data.steps[rows]
    assert steps[0] == 0 and (np.diff(steps) == 10).all()
    human = collect_scene(scene, recovery=None)  # the human's samples: the same start state, then its own drive
    inputs, labels = data.batch(rows[:1])
    assert np.array_equal(inputs["ego_status"][0], human["ego_status"][0])
    assert np.array_equal(inputs["agents"][0], human["agents"][0])
    teacher = dagger._teacher_plan(_start_world(scene).snapshot())
    np.testing.assert_array_equal(labels["target"][0], teacher)
    assert not np.allclose(labels["target"][0], human["target"][0], atol=0.05)  # the teacher's, not the human's
    common = max(set(steps.tolist()) & set(human["step"].tolist()))
    assert common >= 40
    later = data.batch(rows[steps == common])[0]["ego_status"][0]
    human_at = int(np.flatnonzero(human["step"] == common)[0])
    assert not np.array_equal(later, human["ego_status"][human_at])  # the model's drive, not the log


def _start_world(scene) -> World:
    from simdrive.eval.settings import EvalSettings
    from simdrive.world.traffic import DEFAULT_ENGINE

    settings = EvalSettings()
    return World.from_scene(scene, traffic=settings.traffic or DEFAULT_ENGINE, radius=settings.traffic_radius)


def test_sampling_stops_once_the_ego_is_off_the_road(base, monkeypatch):
    scene = split_scenes("navtest-mini")[0]
    calls = []

    def on_road(world):
        calls.append(world.step_count)
        return world.step_count < 30

    monkeypatch.setattr(dagger, "_on_road", on_road)
    arrays = dagger.drive_scene(scene, SHIPPED, every=5)
    assert arrays["step"].tolist() == [0, 5, 10, 15, 20, 25]
    with pytest.raises(ValueError, match="replanning interval"):
        dagger.drive_scene(scene, SHIPPED, every=7)


def test_a_round_is_byte_identical_for_any_worker_count(base, round_one, tmp_path):
    again = dagger.collect_round(base, SHIPPED, tmp_path / "round1", dagger.Round(1, scenes=2, every=10), workers=2)
    for path in sorted(round_one.iterdir()):
        assert path.read_bytes() == (again / path.name).read_bytes(), path.name


def test_the_union_reads_each_part_as_itself_and_holds_out_the_bases_scenes(base, round_one, tmp_path):
    data, extra = DiffVLADataset(base), DiffVLADataset(round_one)
    union = DatasetUnion(data, [extra])
    assert len(union) == len(data) + len(extra)
    picks = np.array([1, len(data) - 1, len(data), len(union) - 1])
    inputs, labels = union.batch(picks)
    mine_in, mine_labels = data.batch(picks[:2])
    theirs_in, theirs_labels = extra.batch(picks[2:] - len(data))
    for key in inputs:
        assert np.array_equal(inputs[key], np.concatenate([mine_in[key], theirs_in[key]])), key
    for key in labels:
        assert np.array_equal(labels[key], np.concatenate([mine_labels[key], theirs_labels[key]])), key
    train, val = union.held_out(0.1, seed=0)
    base_train, base_val = data.held_out(0.1, seed=0)
    assert np.array_equal(val[val < len(data)], base_val) and np.array_equal(train[train < len(data)], base_train)
    assert not set(union.scene_index[train]) & set(union.scene_index[val])
    assert len(val[val >= len(data)]) == 0  # the round drove training scenes only
    foreign = collect("navtest-mini", tmp_path / "other", workers=1, limit=4)
    other_meta = json.loads((foreign / "meta.json").read_text())
    with pytest.raises(DatasetError, match=other_meta["scenes"][3]):
        DatasetUnion(data, [DiffVLADataset(foreign)])


def test_shares_give_each_group_its_share_of_the_draws():
    weights = np.array([1.0, 2.0, 1.0, 1.0, 3.0, 2.0])
    recovery = np.array([0, 1, 0, 0, 0, 0], bool)
    rounds = np.array([0, 0, 0, 1, 1, 0], bool)
    scaled = with_shares(weights, {"pdm_closed": (recovery, 0.3), "dagger": (rounds, 0.2)})
    total = scaled.sum()
    assert scaled[recovery].sum() / total == pytest.approx(0.3)
    assert scaled[rounds].sum() / total == pytest.approx(0.2)
    rest = ~(recovery | rounds)
    np.testing.assert_allclose(scaled[rest] / scaled[rest].sum(), weights[rest] / weights[rest].sum())
    np.testing.assert_array_equal(with_shares(weights, {"a": (recovery, 0.3), "b": (np.zeros(6, bool), 0.5)}),
                                  with_share(weights, recovery, 0.3))  # an empty group is left out
    with pytest.raises(ValueError, match="add up"):
        with_shares(weights, {"a": (recovery, 0.6), "b": (rounds, 0.5)})
    with pytest.raises(ValueError, match="'b'"):
        with_shares(weights, {"a": (recovery, 0.3), "b": (rounds, 1.0)})


def test_stage_three_on_the_aggregate_records_each_rounds_labels(base, round_one, tmp_path):
    first = train_diffvla(base, tmp_path / "base.pt", TINY.replace(guidance_epochs=0), threads=1, progress=False)
    config = TINY.replace(guidance_epochs=1, guidance_dagger_share=0.5)
    path = train_diffvla(base, tmp_path / "round1.pt", config, threads=1, progress=False, init=first,
                         dagger=[round_one])
    meta = json.loads(path.with_suffix(".json").read_text())
    data = meta["data"]
    assert data["samples"] == len(DiffVLADataset(base))  # the base's, as --init checks
    (entry,) = data["dagger"]
    assert entry["number"] == 1 and entry["samples"] == len(DiffVLADataset(round_one)) == entry["train_samples"]
    assert entry["driver_sha256"] == dagger.file_digest(SHIPPED) and entry["teacher"] == "pdm_closed"
    drawn = meta["guidance"]["drawn"]["source"]["dagger"]
    assert drawn["samples"] < 0.5 and 0.35 < drawn["drawn"] < 0.65
    assert meta["init"]["path"] == str(first)


def test_rounds_also_drive_families_the_base_lacks_and_hold_out_their_own_share(base, round_one, tmp_path):
    spec = dagger.Round(1, scenes=2, every=20, extra_split="navtrain-long", extra_scenes=2)
    chosen = dagger.extra_round_scenes(spec)
    assert len(chosen) == 2 and not any(held_out_scene(scene.token) for scene in chosen)
    assert [s.token for s in chosen] == [s.token for s in dagger.extra_round_scenes(spec)]
    assert any(held_out_scene(s.token) for s in split_scenes("navtrain-long"))  # some are held out, never driven
    extra = DiffVLADataset(dagger.collect_round(base, SHIPPED, tmp_path / "extra", spec, workers=1, extra=True))
    assert extra.meta["split"] == "navtrain-long" and set(extra.meta["scenes"]) == {s.token for s in chosen}
    data = DiffVLADataset(base)
    union = DatasetUnion(data, [DiffVLADataset(round_one), extra])
    scenes = len(data.meta["scenes"])
    foreign = union.scene_index[union.offsets[2]:]
    assert (foreign >= scenes).all() and len(set(foreign.tolist())) == 2  # indices of their own, after the base's
    train, val = union.held_out(0.1, seed=0)
    base_train, base_val = data.held_out(0.1, seed=0)
    assert np.array_equal(val[val < len(data)], base_val)  # the base's held-out scenes are as before
    assert set(range(union.offsets[2], len(union))) <= set(train.tolist())  # driven scenes are never held out
    # a held-out scene of another split, had a round driven it, would be validation's
    held = next(s for s in split_scenes("navtrain-long") if held_out_scene(s.token))
    drive = functools.partial(dagger.drive_scene, checkpoint_path=SHIPPED, every=40)
    stray = DiffVLADataset(write_dataset(tmp_path / "stray", [held], drive, "stray", 1,
                                         {"split": "navtrain-long", "dagger": {}}, made=("dagger",)))
    union = DatasetUnion(data, [extra, stray])
    train, val = union.held_out(0.1, seed=0)
    assert set(range(union.offsets[2], len(union))) <= set(val.tolist())
    assert set(range(union.offsets[1], union.offsets[2])) <= set(train.tolist())


def test_rounds_stop_when_the_validation_score_stops_rising_and_a_rerun_redoes_nothing(tmp_path, monkeypatch):
    """run_rounds with its three steps replaced by records: round k drives with round k-1's model, trains on
    every round so far, stops at the first round that does not raise the validation EPDMS; a rerun skips it all."""
    calls = []
    scores = {"init.pt": 0.70, "round1.pt": 0.80, "round2.pt": 0.78, "round3.pt": 0.90}
    init = tmp_path / "init.pt"
    init.write_bytes(b"the release")

    def collect(base_dir, driver, out_dir, spec, workers=2, extra=False):
        calls.append(("collect", Path(out_dir).name, Path(driver).name))
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "meta.json").write_text(json.dumps(
            {"count": 10, "dagger": dagger._round_meta(spec, base_dir, driver)}))

    def train(base_dir, out, config, threads, progress, init, dagger):
        calls.append(("train", Path(out).name, Path(init).name, [Path(d).name for d in dagger]))
        Path(out).write_bytes(Path(out).name.encode())

    monkeypatch.setattr(dagger, "collect_round", collect)
    monkeypatch.setattr("simdrive.agents.diffvla.train.train_diffvla", train)
    monkeypatch.setattr(dagger, "validate", lambda path, split, out, workers: {"epdms": scores[Path(path).name]})
    record = dagger.run_rounds("data/base", init, tmp_path, rounds=3, extra_split="navtrain-long", extra_scenes=5)
    assert calls == [("collect", "round1", "init.pt"), ("collect", "round1-navtrain-long", "init.pt"),
                     ("train", "round1.pt", "init.pt", ["round1", "round1-navtrain-long"]),
                     ("collect", "round2", "round1.pt"), ("collect", "round2-navtrain-long", "round1.pt"),
                     ("train", "round2.pt", "round1.pt", ["round1", "round1-navtrain-long", "round2",
                                                          "round2-navtrain-long"])]
    assert record["best"] == {"checkpoint": str(tmp_path / "round1.pt"), "validation_epdms": 0.80}
    assert [r["round"] for r in json.loads((tmp_path / "rounds.json").read_text())["rounds"]] == [1, 2]
    calls.clear()
    dagger.run_rounds("data/base", init, tmp_path, rounds=3, extra_split="navtrain-long", extra_scenes=5)
    assert calls == []  # everything finished is kept
    init.write_bytes(b"another release")  # round 1's driver changed: its data and model are redone
    dagger.run_rounds("data/base", init, tmp_path, rounds=1, extra_split="navtrain-long", extra_scenes=5)
    assert [c[:2] for c in calls] == [("collect", "round1"), ("collect", "round1-navtrain-long"),
                                      ("train", "round1.pt")]


def test_an_aimed_round_draws_only_its_families_and_unaimed_rounds_are_recorded_as_before(base):
    data = DiffVLADataset(base)
    families = {token.rpartition("-")[0] for token in data.meta["scenes"]}
    family = sorted(families)[0]
    aimed = dagger.Round(1, scenes=50, families=(family,))
    chosen = dagger.round_scenes(data, aimed)
    assert chosen and {data.meta["scenes"][k].rpartition("-")[0] for k in chosen} == {family}
    extra = dagger.extra_round_scenes(dagger.Round(1, scenes=1, extra_split="navtrain-long", extra_scenes=500,
                                                   families=("two_way",)))
    assert extra and {s.token.rpartition("-")[0] for s in extra} == {"two_way"}
    assert "families" not in dagger.Round(1).to_dict()  # the rounds of earlier roots still compare equal
    assert aimed.to_dict()["families"] == [family]
    assert aimed.draw_seed("dagger") != dagger.Round(1).draw_seed("dagger")
    with pytest.raises(ValueError, match="Round.families: unknown family 'exits'"):
        dagger.Round(1, families=("exits",))


def test_aimed_rounds_aggregate_prior_rounds_and_validate_over_several_splits(tmp_path, monkeypatch):
    calls = []
    init = tmp_path / "init.pt"
    init.write_bytes(b"round 1 of another root")

    def collect(base_dir, driver, out_dir, spec, workers=2, extra=False):
        calls.append(("collect", Path(out_dir).name, spec.families))
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "meta.json").write_text(json.dumps(
            {"count": 10, "dagger": dagger._round_meta(spec, base_dir, driver)}))

    def train(base_dir, out, config, threads, progress, init, dagger):
        calls.append(("train", [Path(d).name for d in dagger]))
        Path(out).write_bytes(b"model")

    def run_eval(agent, split, settings, out, workers, resume, agent_args):
        calls.append(("eval", split, Path(out).name))
        return type("Summary", (), {"combined": {"a": 0.9, "b": 0.6}[split], "evaluated": {"a": 30, "b": 10}[split],
                                    "out": split})()

    monkeypatch.setattr(dagger, "collect_round", collect)
    monkeypatch.setattr("simdrive.agents.diffvla.train.train_diffvla", train)
    monkeypatch.setattr("simdrive.eval.runner.run_eval", run_eval)
    monkeypatch.setattr("simdrive.report.leaderboard.read_run", lambda out: out)
    monkeypatch.setattr("simdrive.report.leaderboard.episode_values",
                        lambda run: {"episode_score": np.full(4, {"a": 0.8, "b": 0.4}[run])})
    record = dagger.run_rounds("data/base", init, tmp_path / "aimed", rounds=1, validation=["a", "b"],
                               families=("exit", "exit_hard"), prior=[tmp_path / "old" / "round1"])
    assert calls[:2] == [("eval", "a", "eval-round0"), ("eval", "b", "eval-round0-b")]
    assert calls[2:4] == [("collect", "round1", ("exit", "exit_hard")), ("train", ["round1", "round1"])]
    scores = record["rounds"][0]["validation"]
    assert scores["epdms"] == 0.825 and scores["episode_score"] == 0.7 and scores["scenes"] == 40  # over 40 scenes
    assert [part["split"] for part in scores["splits"]] == ["a", "b"]
    assert record["families"] == ["exit", "exit_hard"] and record["prior"] == [str(tmp_path / "old" / "round1")]
