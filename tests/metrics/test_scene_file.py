"""The `simdrive score` entry point: scene files in, sub-metrics and score out; one-line errors."""

from __future__ import annotations

import json
import math

import pytest
from metric_helpers import GOLDEN
from simdrive.metrics.scene_file import main

SCENE = GOLDEN / "ec_no_partner.json"


def load() -> dict:
    return json.loads(SCENE.read_text())


def write(tmp_path, data, name="scene.json") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return str(path)


def test_score_json(capsys):
    assert main([str(SCENE), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["score"] == pytest.approx(11.5 / 14)
    assert out["metrics"]["ego_progress"] == pytest.approx(0.5)
    assert out["metrics"]["two_frame_extended_comfort"] is None


def test_score_text(capsys):
    assert main([str(SCENE)]) == 0
    out = capsys.readouterr().out
    assert "score: 0.821429" in out and "ego_progress" in out and "0.5000" in out


def test_human_filter_switch(capsys):
    path = str(GOLDEN / "hf_nc.json")
    assert main([path, "--json"]) == 0
    on = json.loads(capsys.readouterr().out)
    assert main([path, "--json", "--no-human-filter"]) == 0
    off = json.loads(capsys.readouterr().out)
    assert on["metrics"]["no_at_fault_collisions"] == 1.0 and off["metrics"]["no_at_fault_collisions"] == 0.0
    assert off["score"] == 0.0 < on["score"]


def _error(capsys, tmp_path, data) -> str:
    path = write(tmp_path, data)
    assert main([path]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert path in lines[0]
    return lines[0]


def test_missing_field(capsys, tmp_path):
    data = load()
    del data["ego"]["heading"]
    assert "field 'ego.heading': missing" in _error(capsys, tmp_path, data)


def test_wrong_shape(capsys, tmp_path):
    data = load()
    data["map"]["lanes"][0]["polygon"] = [[0, 0, 1], [1, 0, 1], [1, 1, 1]]
    assert "field 'map.lanes[0].polygon[0]'" in _error(capsys, tmp_path, data)


def test_nan(capsys, tmp_path):
    data = load()
    text = json.dumps(data).replace('"y": [0.0', '"y": [NaN', 1)
    path = tmp_path / "nan.json"
    path.write_text(text)
    assert main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "field 'ego.y'" in err and "NaN" in err and str(path) in err


def test_unknown_object_type(capsys, tmp_path):
    data = json.loads((GOLDEN / "nc_front.json").read_text())
    data["objects"][0]["type"] = "pedestrian"
    msg = _error(capsys, tmp_path, data)
    assert "field 'objects[0].type'" in msg and "pedestrian" in msg


def test_mismatched_lengths_refused(capsys, tmp_path):
    data = load()
    data["ego"]["v_lon"] = data["ego"]["v_lon"][:-1]
    assert "field 'ego.v_lon': length 40, expected 41" in _error(capsys, tmp_path, data)


def test_mismatched_object_lengths_refused(capsys, tmp_path):
    data = json.loads((GOLDEN / "nc_front.json").read_text())
    data["objects"][0]["vx"] = data["objects"][0]["vx"][:10]
    assert "field 'objects[0].vx': length 10, expected 41" in _error(capsys, tmp_path, data)


def test_red_light_length_refused(capsys, tmp_path):
    data = json.loads((GOLDEN / "tlc_red.json").read_text())
    data["map"]["connectors"][0]["red"] = [True]
    assert "field 'map.connectors[0].red'" in _error(capsys, tmp_path, data)


def test_not_json(capsys, tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{ not json")
    assert main([str(path)]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_missing_file(capsys, tmp_path):
    assert main([str(tmp_path / "nope.json")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_usage_error(capsys):
    assert main([]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_reference_as_trajectory(capsys, tmp_path):
    data = load()
    ref_ego = json.loads((GOLDEN / "ep_agent_only.json").read_text())["ego"]  # 10 m/s: 40 m
    data["reference"] = {"ego": ref_ego}
    assert main([write(tmp_path, data), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["metrics"]["ego_progress"] == pytest.approx(0.5)
    assert math.isclose(out["progress_m"], 20.0)
