import itertools
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from simdrive.scenarios import (
    ScenarioError,
    family_names,
    load_family,
    load_split,
    make_token,
    parse_token,
    scene,
    split_names,
    split_scenes,
)

ROOT = Path(__file__).resolve().parents[1]
GOOD = (ROOT / "scenarios" / "families" / "highway_sparse.toml").read_text()


def test_shipped_families_cover_the_base_roads():
    roads = {load_family(name).road for name in family_names()}
    assert roads >= {"highway", "merge", "exit", "roundabout", "intersection", "two_way"}
    assert {"highway_sparse", "highway_dense"} <= set(family_names())
    assert load_family("highway_dense").traffic.density > 2 * load_family("highway_sparse").traffic.density


def test_split_sizes_and_disjoint_seeds():
    sizes = {name: len(split_scenes(name)) for name in split_names()}
    assert sizes["navtest-mini"] == 32 and sizes["navtest"] >= 300 and sizes["navhard"] >= 200
    assert sizes["navtrain"] >= 2000
    tokens = {name: {s.token for s in split_scenes(name)} for name in split_names()}
    assert all(len(tokens[name]) == sizes[name] for name in split_names())  # no scene twice
    assert tokens["navtest-mini"] <= tokens["navtest"]
    assert sizes["navlong"] >= 160 and sizes["navfresh"] == 64
    tests = ("navtest", "navhard", "navholdout", "navlong", "navfresh", "navholdout-long")
    training = tokens["navtrain"] | tokens["navtrain-long"]
    for index, name in enumerate(tests):  # the test splits and the hold-outs share no scene, nor with training's
        assert not tokens[name] & training and all(not tokens[name] & tokens[o] for o in tests[index + 1:])
    # nor a seed: every split (navtest-mini is navtest's) and DiffVLA's own hold-out has seeds of its own
    seeds = {name: {s.seed for s in split_scenes(name)} for name in split_names() if name != "navtest-mini"}
    seeds["base-holdout"] = {s.seed for s in split_scenes(str(ROOT / "examples" / "base-holdout.toml"))}
    for name, other in itertools.combinations(seeds, 2):
        assert not seeds[name] & seeds[other], (name, other, sorted(seeds[name] & seeds[other])[:5])
    assert min(seeds["navlong"]) >= 4000 and max(seeds["navlong"]) < 5000  # the ranges docs/scenarios.md gives
    assert min(seeds["navfresh"]) >= 6000 and max(seeds["navfresh"]) < 7000
    assert min(seeds["navholdout-long"]) >= 7000 and max(seeds["navholdout-long"]) < 8000
    base = {"highway_sparse", "highway_dense", "merge", "exit", "roundabout", "intersection"}
    tested = {s.family for name in tests if name not in ("navlong", "navholdout-long") for s in split_scenes(name)}
    train = {s.family for s in split_scenes("navtrain")}
    assert train == base | tested  # training covers what the stage-one splits test
    # navlong's closed-loop families go beyond navtrain: the three it lacks are navtrain-long's, which DiffVLA's
    # DAgger rounds drive (docs/diffvla.md)
    extra = {s.family for s in split_scenes("navtrain-long")}
    assert {s.family for s in split_scenes("navlong")} - train == extra == {"exit_hard", "intersection_signalised",
                                                                            "two_way"}
    assert {s.family for s in split_scenes("navholdout-long")} - train <= extra  # its validation: covered too
    assert {s.family for s in split_scenes("navtest-mini")} == {s.family for s in split_scenes("navtest")}
    assert {s.family for s in split_scenes("navfresh")} == {s.family for s in split_scenes("navtest")}
    holdout = {s.token for s in split_scenes(str(ROOT / "examples" / "base-holdout.toml"))}  # DiffVLA's own
    assert len(holdout) == 48 and not holdout & set().union(*tokens.values())


def test_recipes_screen_seed_ranges_of_their_own():
    """No two recipes (nor navtrain) screen the same seed: a fresh split's seeds were never looked at."""
    from simdrive.scenarios import load_recipe, recipe_names

    ranges = {name: {seed for entry in load_recipe(name).pool for seed in entry.seeds()}
              for name in recipe_names() if not load_recipe(name).subset_of}
    ranges["navtrain"] = {s.seed for s in split_scenes("navtrain")}
    ranges["navtrain-long"] = {s.seed for s in split_scenes("navtrain-long")}
    for name, other in itertools.combinations(ranges, 2):
        assert not ranges[name] & ranges[other], (name, other)


def test_curated_splits_name_every_seed_and_how_they_were_chosen():
    for name in ("navtest", "navhard", "navtest-mini", "navholdout", "navlong", "navfresh", "navholdout-long"):
        split = load_split(name)
        assert all(entry.seeds is not None for entry in split.scenes)  # listed, not a range
        curation = split.curation
        assert curation.kept == len(split_scenes(name)) <= curation.screened and curation.code_version
        if name != "navtest-mini":  # the filter says which protocol screened
            protocol = "closed-loop-long" if name in ("navlong", "navholdout-long") else "stage-one"
            assert curation.filter.startswith(f"{protocol} EPDMS (protocol {protocol}"), name
    assert load_split("navtest").curation.thresholds["trivial_max"] <= 0.8
    assert load_split("navtest-mini").curation.subset_of == "navtest"


def test_tokens_are_stable_and_readable():
    assert make_token("highway_dense", 1000) == "highway_dense-001000"
    assert parse_token("highway_dense-001000") == ("highway_dense", 1000)
    assert scene("merge-001003").seed == 1003
    with pytest.raises(ScenarioError, match="not of the form"):
        parse_token("merge")
    with pytest.raises(ScenarioError, match="unknown"):
        scene("no_such_family-000001")


def _write(tmp_path, text, name="highway_sparse.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("edit, field, value", [
    (lambda t: t + "\nunknown_field = 3\n", "ego.unknown_field", "3"),
    (lambda t: "top_level_typo = 1\n" + t, "top_level_typo", "1"),
    (lambda t: t.replace("lanes = 3", 'lanes = "three"'), "road_params.lanes", "'three'"),
    (lambda t: t.replace("density = 10.0", "density = -4.0"), "traffic.density", "-4.0"),
    (lambda t: t.replace('road = "highway"', 'road = "moon"'), "road", "'moon'"),
    (lambda t: t.replace("speed = [22.0, 28.0]", "speed = [28.0, 22.0]"), "traffic.speed", "28.0"),
])
def test_bad_family_files_give_one_clear_line(tmp_path, edit, field, value):
    path = _write(tmp_path, edit(GOOD))
    with pytest.raises(ScenarioError) as caught:
        load_family(str(path))
    message = str(caught.value)
    assert "\n" not in message
    assert str(path) in message and f"'{field}'" in message and value in message


def test_missing_file_and_missing_field(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_family(str(tmp_path / "absent.toml"))
    path = _write(tmp_path, GOOD.replace('road = "highway"\n', ""))
    with pytest.raises(ScenarioError, match=r"field 'road': Field required"):
        load_family(str(path))


def test_bad_split_names_its_family(tmp_path):
    path = _write(tmp_path, 'name = "x"\ndescription = ""\n[[scenes]]\nfamily = "nope"\nfirst_seed = 1\ncount = 2\n',
                  "x.toml")
    with pytest.raises(ScenarioError, match=r"field 'scenes.0.family'.*'nope'"):
        load_split(str(path))


def test_cli_prints_one_error_line(tmp_path):
    path = _write(tmp_path, GOOD.replace("density = 10.0", "density = -4.0"))
    done = subprocess.run([sys.executable, "-m", "simdrive.cli", "scenarios", "show", str(tmp_path / "families/x")],
                          capture_output=True, text=True)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1
    families = tmp_path / "families"
    families.mkdir()
    bad = families / "highway_sparse.toml"
    bad.write_text(path.read_text())
    done = subprocess.run([sys.executable, "-m", "simdrive.cli", "scenarios", "show", str(bad)],
                          capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"simdrive: error: {bad}: field 'traffic.density': Input should be greater than or equal to 0 (value: -4.0)"]


def test_wheel_ships_scenario_files(tmp_path):
    """A non-editable install finds the scenario files: they are package data of simdrive.scenarios."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("simdrive-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for family in family_names():
        assert f"simdrive/scenarios/families/{family}.toml" in names
    assert "simdrive/scenarios/splits/navtest-mini.toml" in names
    assert "simdrive/scenarios/curation/navtest.toml" in names  # `simdrive curate navtest` works installed
    assert {"simdrive/agents/registry.py", "simdrive/world/world.py"} <= names
    assert "simdrive/metrics/__init__.py" in names


def _error(path, loader=load_family) -> str:
    """The one-line ScenarioError that loading `path` gives."""
    with pytest.raises(ScenarioError) as caught:
        loader(str(path))
    message = str(caught.value)
    assert "\n" not in message and str(path) in message
    return message


def _family(tmp_path, edit, name="highway_sparse"):
    text = (ROOT / "scenarios" / "families" / f"{name}.toml").read_text()
    changed = edit(text)
    assert changed != text, "the edit must change the file"
    return _write(tmp_path, changed, f"{name}.toml")


START = "start_position = [150.0, 250.0]"


@pytest.mark.parametrize("name, edit, field, value, says", [
    # names the road does not have
    ("highway_sparse", lambda t: t.replace('start_edge = ["0", "1"]', 'start_edge = ["0", "9"]'),
     "ego.start_edge", "['0', '9']", "not an edge"),
    ("highway_sparse", lambda t: t.replace("start_lane = 1", "start_lane = 3"), "ego.start_lane", "3", "3 lanes"),
    ("highway_sparse", lambda t: t.replace('goals = ["1"]', 'goals = ["1", "2"]'), "ego.goals.1", "'2'",
     "not reachable"),
    ("roundabout", lambda t: t.replace('"wxr"]', '"nowhere"]'), "ego.goals.2", "'nowhere'", "not reachable"),
    ("intersection", lambda t: t.replace('start_edge = ["o0", "ir0"]', 'start_edge = ["o0", "ir1"]'),
     "ego.start_edge", "['o0', 'ir1']", "not an edge"),
    ("exit", lambda t: t.replace('"1:2" = 3', '"1:2" = 4'), "ego.route_lanes.1:2", "4", "4 lanes"),
    ("exit", lambda t: t.replace('"1:2" = 3', '"1:2" = -1'), "ego.route_lanes.1:2", "-1", "4 lanes"),
    ("exit", lambda t: t.replace('"1:2" = 3', '"1:9" = 3'), "ego.route_lanes.1:9", "'1:9'", "not an edge"),
    # starts off the road, or too close to the route's end
    ("highway_sparse", lambda t: t.replace(START, "start_position = [150.0, 2500.0]"), "ego.start_position",
     "2500.0", "on the start lane"),
    ("highway_sparse", lambda t: t.replace(START, "start_position = -5.0"), "ego.start_position", "-5.0",
     "on the start lane"),
    ("highway_sparse", lambda t: t.replace(START, "start_position = [1900.0, 1990.0]"), "ego.start_position",
     "1990.0", "route"),
    ("intersection", lambda t: t.replace("start_position = [30.0, 50.0]", "start_position = 95.0"),
     "ego.start_position", "95.0", "route"),
    ("two_way", lambda t: t.replace("gap = [30.0, 45.0]", "gap = [30.0, 2900.0]"), "traffic.leader.gap", "2900.0",
     "on the start lane"),
    ("highway_hard", lambda t: t.replace("start_lane = 1", "start_lane = 0"), "traffic.cut_in.side", "'left'",
     "no lane"),
    # an exit lane that does not fit on the road
    ("exit", lambda t: t.replace("exit_position = 400.0", "exit_position = 1450.0"), "road_params.exit_position",
     "1450.0", "length"),
])
def test_family_must_fit_its_road(tmp_path, name, edit, field, value, says):
    message = _error(_family(tmp_path, edit, name))
    assert f"field '{field}'" in message and value in message and says in message, message


@pytest.mark.parametrize("edit, field, value", [
    (lambda t: t.replace("speed = [22.0, 28.0]", "speed = [22.0, inf]"), "traffic.speed.high", "inf"),
    (lambda t: t.replace("speed = [22.0, 28.0]", "speed = nan"), "traffic.speed.low", "nan"),
    (lambda t: t.replace("speed = [22.0, 27.0]", "speed = [-inf, 27.0]"), "ego.speed.low", "-inf"),
    (lambda t: t.replace(START, "start_position = [150.0, inf]"), "ego.start_position.high", "inf"),
    (lambda t: t.replace("density = 10.0", "density = nan"), "traffic.density", "nan"),
    (lambda t: t.replace("spawn_ahead = 100.0", "spawn_ahead = inf"), "traffic.spawn_ahead", "inf"),
    (lambda t: t.replace("length = 2000.0", "length = nan"), "road_params.length", "nan"),
    (lambda t: t.replace("duration = 12.0", "duration = nan"), "duration", "nan"),
    (lambda t: t.replace("politeness = [0.0, 0.5]", "politeness = [nan, 0.5]"), "traffic.mobil.politeness.low",
     "nan"),
])
def test_every_number_is_finite(tmp_path, edit, field, value):
    message = _error(_family(tmp_path, edit))
    assert f"field '{field}'" in message and f"(value: {value})" in message and "finite" in message, message
    assert "below" not in message  # not the misleading "range high nan is below low nan"


@pytest.mark.parametrize("edit, field, value", [
    (lambda t: t.replace("density = 10.0", "density = true"), "traffic.density", "True"),
    (lambda t: t.replace("density = 10.0", 'density = "10"'), "traffic.density", "'10'"),
    (lambda t: t.replace("lanes = 3", "lanes = true"), "road_params.lanes", "True"),
    (lambda t: t.replace("lanes = 3", "lanes = 3.5"), "road_params.lanes", "3.5"),
    (lambda t: t.replace("start_lane = 1", "start_lane = false"), "ego.start_lane", "False"),
    (lambda t: t.replace("speed = [22.0, 28.0]", "speed = [true, 28.0]"), "traffic.speed.low", "True"),
    (lambda t: t.replace("speed = [22.0, 28.0]", "speed = true"), "traffic.speed", "True"),
    (lambda t: t + "lane_change = 1\n", "ego.lane_change", "1"),
])
def test_numbers_and_booleans_are_not_mixed_up(tmp_path, edit, field, value):
    message = _error(_family(tmp_path, edit))
    assert f"field '{field}'" in message and f"(value: {value})" in message, message


def test_integers_are_numbers(tmp_path):
    path = _family(tmp_path, lambda t: t.replace("density = 10.0", "density = 10").replace(START,
                                                                                          "start_position = 200"))
    family = load_family(str(path))
    assert family.traffic.density == 10.0 and family.ego.start_position.high == 200.0


SPLIT_HEAD = 'name = "x"\ndescription = ""\n'


def _entry(family='"highway_sparse"', first_seed="1000", count="5"):
    return f"[[scenes]]\nfamily = {family}\nfirst_seed = {first_seed}\ncount = {count}\n"


@pytest.mark.parametrize("body, field, value, says", [
    (_entry(count="1e8"), "scenes.0.count", "100000000.0", "integer"),
    (_entry(count="100000000"), "scenes.0.count", "100000000", "100000"),
    (_entry(count="0"), "scenes.0.count", "0", "1"),
    (_entry(first_seed="-1"), "scenes.0.first_seed", "-1", "0"),
    (_entry(first_seed="1000000"), "scenes.0.first_seed", "1000000", "999999"),
    (_entry(first_seed="999998", count="5"), "scenes.0.count", "5", "999999"),
    (_entry(count="true"), "scenes.0.count", "True", "integer"),
    (_entry(first_seed="1000.0"), "scenes.0.first_seed", "1000.0", "integer"),
    (_entry('"families/highway_sparse.toml"'), "scenes.0.family", "'families/highway_sparse.toml'", "plain"),
    (_entry('"highway_sparse.toml"'), "scenes.0.family", "'highway_sparse.toml'", "plain"),
    (_entry('"/tmp/highway_sparse"'), "scenes.0.family", "'/tmp/highway_sparse'", "plain"),
    ("scenes = []\n", "scenes", "[]", "at least one"),
    (_entry() + _entry('"merge"') + _entry(first_seed="1004", count="10"), "scenes.2", "1004", "scenes.0"),
    (_entry(first_seed="1000", count="50") + _entry(first_seed="1010", count="1"), "scenes.1", "1010", "scenes.0"),
])
def test_bad_splits_give_one_clear_line(tmp_path, body, field, value, says):
    message = _error(_write(tmp_path, SPLIT_HEAD + body, "x.toml"), load_split)
    assert f"field '{field}'" in message and value in message and says in message, message
    assert "more" not in message  # one mistake, one error (no knock-on "at least one entry")


def test_a_split_of_millions_of_scenes_is_one_clear_error(tmp_path):
    """200 entries of 100,000 seeds (2e7 scenes) used to end in a MemoryError traceback."""
    body = "".join(_entry(first_seed=str(100_000 * (i % 9)), count="100000") for i in range(200))
    path = _write(tmp_path, SPLIT_HEAD + body, "huge.toml")
    with pytest.raises(ScenarioError, match=r"field 'scenes': 20000000 scenes in 200 entries, at most 1000000"):
        split_scenes(str(path))


def test_split_may_list_a_family_twice_with_disjoint_seeds(tmp_path):
    path = _write(tmp_path, SPLIT_HEAD + _entry(count="5") + _entry('"merge"') + _entry(first_seed="1005"), "x.toml")
    assert [s.seed for s in split_scenes(str(path)) if s.family == "highway_sparse"] == list(range(1000, 1010))


@pytest.mark.parametrize("loader", [load_family, load_split])
def test_unreadable_files_give_a_scenario_error(tmp_path, loader):
    path = tmp_path / "highway_sparse.toml"
    path.write_bytes(GOOD.encode().replace(b"Three-lane", b"Three\xff-lane"))
    assert "UTF-8" in _error(path, loader)
    folder = tmp_path / "folder" / "highway_sparse.toml"
    folder.mkdir(parents=True)
    assert "cannot be read" in _error(folder, loader)
    deep = _write(tmp_path / "folder", "a = " + "[" * 5000 + "]" * 5000, "deep.toml")
    assert "not valid TOML" in _error(deep, loader)


def test_any_file_content_gives_a_scenario_error_or_a_family(tmp_path):
    """Truncations and byte noise: the loaders raise ScenarioError, never another exception type."""
    import random

    rng = random.Random(0)
    cuts = [GOOD[:end] for end in range(0, len(GOOD), 17)]
    noise = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80))) for _ in range(40)]
    for index, content in enumerate([c.encode() for c in cuts] + noise):
        path = tmp_path / str(index) / "highway_sparse.toml"
        path.parent.mkdir()
        path.write_bytes(content)
        try:
            load_family(str(path))
        except ScenarioError as error:
            assert str(path) in str(error) and "\n" not in str(error)


def test_shipped_scenes_are_unchanged():
    assert {name: len(split_scenes(name)) for name in split_names()} == {
        "navhard": 206, "navholdout": 64, "navtest": 320, "navtest-mini": 32, "navtrain": 2200, "navlong": 180,
        "navfresh": 64, "navtrain-long": 300, "navholdout-long": 88}


def test_a_broken_packaged_file_is_named(tmp_path, monkeypatch):
    """Listing goes through names: a broken packaged family is a ScenarioError naming it, also via a split."""
    import simdrive.scenarios as scenarios

    for kind in ("families", "splits"):
        (tmp_path / kind).mkdir()
    broken = tmp_path / "families" / "broken_family.toml"
    broken.write_bytes(b"name = \"broken_family\"\ndescription = \"caf\xe9\"\n")
    (tmp_path / "splits" / "uses_broken.toml").write_text(SPLIT_HEAD + _entry('"broken_family"'))
    monkeypatch.setattr(scenarios, "_data_dir", lambda kind: tmp_path / kind)
    assert scenarios.family_names() == ["broken_family"]
    with pytest.raises(ScenarioError, match=f"^{broken}: not UTF-8"):
        scenarios.load_family("broken_family")
    with pytest.raises(ScenarioError, match=r"uses_broken.toml: field 'scenes.0.family': .*broken_family.toml: not"):
        scenarios.load_split("uses_broken")


def _seeds_entry(family='"highway_sparse"', seeds="[1003, 1000, 1007]"):
    return f"[[scenes]]\nfamily = {family}\nseeds = {seeds}\n"


def test_a_split_may_name_every_seed_in_its_own_order(tmp_path):
    path = _write(tmp_path, SPLIT_HEAD + _seeds_entry() + _entry('"merge"', count="2"), "x.toml")
    assert [s.token for s in split_scenes(str(path))] == [
        "highway_sparse-001003", "highway_sparse-001000", "highway_sparse-001007", "merge-001000", "merge-001001"]


@pytest.mark.parametrize("body, field, value, says", [
    (_seeds_entry(seeds="[1000, 1001, 1000]"), "scenes.0.seeds", "1000", "twice"),
    (_seeds_entry(seeds="[]"), "scenes.0.seeds", "[]", "1 to"),
    (_seeds_entry(seeds="[1000, -1]"), "scenes.0.seeds.1", "-1", "0"),
    (_seeds_entry(seeds="[1000, 1.5]"), "scenes.0.seeds.1", "1.5", "integer"),
    (_seeds_entry() + "first_seed = 1000\n", "scenes.0.seeds", "1003", "not both"),
    ('[[scenes]]\nfamily = "merge"\nfirst_seed = 3\n', "scenes.0.count", "", "missing"),
    (_seeds_entry() + _entry(first_seed="1005", count="5"), "scenes.1", "1007", "scenes.0"),
    (_seeds_entry() + "[curation]\nrecipe = 3\n", "curation.recipe", "3", "string"),
])
def test_bad_seed_lists_give_one_clear_line(tmp_path, body, field, value, says):
    message = _error(_write(tmp_path, SPLIT_HEAD + body, "x.toml"), load_split)
    assert f"field '{field}'" in message and value in message and says in message, message


RECIPE_HEAD = 'name = "r"\ndescription = ""\n'


def _pool(family='"merge"', keep=2, first_seed=1000, count=5):
    seeds = "" if first_seed is None else f"first_seed = {first_seed}\ncount = {count}\n"
    return f"[[pool]]\nfamily = {family}\nkeep = {keep}\n{seeds}"


@pytest.mark.parametrize("body, field, value, says", [
    (_pool(keep=6), "pool.0.keep", "6", "more than"),
    (_pool() + _pool(), "pool", "merge", "two entries"),
    (_pool('"no_such"'), "pool.0.family", "no_such", "unknown"),
    (_pool(first_seed=None), "pool.0.first_seed", "None", "needs them"),
    ('subset_of = "navtest"\n' + _pool(), "pool.0.first_seed", "1000", "subset"),
    ('subset_of = "no_split"\n' + _pool(first_seed=None), "subset_of", "no_split", "unknown"),
    ("[filter]\ntrivial_max = 1.5\n" + _pool(), "filter.trivial_max", "1.5", "1"),
    ('[filter]\nprotocol = "two-stage"\n' + _pool(), "filter.protocol", "two-stage", "'closed-loop-long'"),
    ("[filter]\nprotocol = 3\n" + _pool(), "filter.protocol", "3", "stage-one"),
    ("pool = []\n", "pool", "[]", "at least one"),
])
def test_bad_curation_recipes_give_one_clear_line(tmp_path, body, field, value, says):
    from simdrive.scenarios import load_recipe

    message = _error(_write(tmp_path, RECIPE_HEAD + body, "r.toml"), load_recipe)
    assert f"field '{field}'" in message and value in message and says in message, message


def test_shipped_recipes_load_and_name_their_splits():
    from simdrive.scenarios import load_recipe, recipe_names

    for name in recipe_names():
        recipe = load_recipe(name)
        assert recipe.name == name and name in split_names()
        curation = load_split(name).curation
        assert curation is not None and curation.recipe == name  # the split says how it was made
        assert curation.kept == len(split_scenes(name))
