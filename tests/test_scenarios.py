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
    assert 28 <= sizes["navtest-mini"] <= 36
    assert 280 <= sizes["navtest"] <= 320
    assert sizes["navtrain"] >= 2000
    train = {s.token for s in split_scenes("navtrain")}
    for test_split in ("navtest", "navtest-mini"):
        assert not train & {s.token for s in split_scenes(test_split)}
    assert {s.token for s in split_scenes("navtest-mini")} <= {s.token for s in split_scenes("navtest")}
    base = {"highway_sparse", "highway_dense", "merge", "exit", "roundabout", "intersection"}
    for name in split_names():
        tokens = [s.token for s in split_scenes(name)]
        assert len(tokens) == len(set(tokens))
        if name != "navhard":  # the original splits cover the original families; navhard the hard and new ones
            assert {s.family for s in split_scenes(name)} == base
    hard = {s.family for s in split_scenes("navhard")}
    assert sizes["navhard"] >= 200 and hard == set(family_names()) - base
    assert not {s.token for s in split_scenes("navhard")} & (train | {s.token for s in split_scenes("navtest")})
    assert not {s.seed for s in split_scenes("navhard")} & {s.seed for s in split_scenes("navtrain")}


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
    assert {"simdrive/agents/registry.py", "simdrive/world/world.py"} <= names
    assert "simdrive/metrics/__init__.py" in names
