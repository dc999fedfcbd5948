import os
import subprocess
import sys
from pathlib import Path

import pytest

from simdrive.cli import main


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    for command in ("scenarios", "sim", "score"):
        assert command in out


def test_console_script_is_installed():
    done = subprocess.run([sys.executable.replace("python", "simdrive"), "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "scenarios" in done.stdout


def test_scenarios_list_counts(capsys):
    assert main(["scenarios", "list"]) == 0
    out = capsys.readouterr().out
    assert "navtest-mini      32 scenes" in out and "navtrain        2200 scenes" in out
    assert "roundabout" in out and "intersection" in out


def test_scenarios_show_family_and_split(capsys):
    assert main(["scenarios", "show", "merge"]) == 0
    assert '"road": "merge"' in capsys.readouterr().out
    assert main(["scenarios", "show", "navtest-mini"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 34 and lines[2].strip() == "highway_sparse-001000"
    assert lines[1].startswith("curated by `simdrive curate navtest-mini`: 32 kept of 320 screened")
    assert main(["scenarios", "show", "nothing"]) == 2
    assert "no family or split named 'nothing'" in capsys.readouterr().err


def test_sim_one_scene_reports_what_happened(capsys):
    assert main(["sim", "--scenario", "highway_sparse-001001", "--agent", "constant_velocity"]) == 0
    out = capsys.readouterr().out
    assert "scene highway_sparse-001001  agent constant_velocity  24 plans, 120 steps (12.0 s)" in out
    assert "collision     no" in out
    assert main(["sim", "--scenario", "highway_sparse-001001", "--agent", "nobody"]) == 2
    assert "unknown agent 'nobody'" in capsys.readouterr().err


def test_sim_has_the_plan_time_limit_of_eval(capsys, tmp_path, monkeypatch):
    """An agent that hangs in `plan` used to hang `simdrive sim` too: past --plan-time-limit the scene fails (one
    line, exit 1), and in a split the other scenes are still driven."""
    assert main(["sim", "--scenario", "highway_sparse-001001", "--agent", "tests.test_runner:SlowAgent",
                 "--plan-time-limit", "0.5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("simdrive: scene highway_sparse-001001: agent tests.test_runner:SlowAgent failed: timeout")
    assert len(err.splitlines()) == 1
    import csv

    from tests.test_runner import SPLIT

    split = tmp_path / "tiny.toml"
    split.write_text(SPLIT)
    monkeypatch.setenv("SIMDRIVE_NO_PROGRESS", "1")
    assert main(["sim", "--split", str(split), "--agent", "tests.test_runner:ExitingAgent", "--out",
                 str(tmp_path)]) == 0
    with next(tmp_path.glob("sim_*.csv")).open() as stream:
        rows = {row["token"]: row for row in csv.DictReader(stream)}
    assert rows["highway_sparse-001000"]["error"] == "agent raised SystemExit: 4"
    assert [row["error"] for token, row in rows.items() if token != "highway_sparse-001000"] == ["", ""]
    assert "1 failed" in capsys.readouterr().out


def test_stock_traffic_is_selectable_and_drives_the_same(capsys):
    """`--traffic stock` runs highway-env's own traffic; the fast engine is bit-identical, so the report is too."""
    assert main(["sim", "--scenario", "merge-001001", "--agent", "constant_velocity", "--traffic", "stock"]) == 0
    stock = capsys.readouterr().out
    assert main(["sim", "--scenario", "merge-001001", "--agent", "constant_velocity"]) == 0
    assert capsys.readouterr().out == stock
    assert main(["sim", "--scenario", "merge-001001", "--agent", "constant_velocity", "--traffic", "warp"]) == 2
    assert "unknown traffic engine 'warp'" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["leaderboard", "regress", "score"])
def test_forwarded_commands_show_their_own_help(command, capsys):
    with pytest.raises(SystemExit) as stop:
        main([command, "--help"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: simdrive {command}")


def test_scenarios_list_shows_a_broken_file_and_everything_else(tmp_path, monkeypatch, capsys):
    import shutil

    import simdrive.scenarios as scenarios

    from simdrive.cli import main

    for kind in ("families", "splits"):
        shutil.copytree(scenarios._data_dir(kind), tmp_path / kind)
    (tmp_path / "families" / "broken_family.toml").write_bytes(b'name = "broken_family"\ndescription = "caf\xe9"\n')
    monkeypatch.setattr(scenarios, "_data_dir", lambda kind: tmp_path / kind)
    scenarios.load_family.cache_clear()
    scenarios.load_split.cache_clear()
    try:
        assert main(["scenarios", "list"]) == 1
    finally:
        scenarios.load_family.cache_clear()
        scenarios.load_split.cache_clear()
    out = capsys.readouterr().out
    assert "broken_family    error: " in out and "not UTF-8" in out
    assert "highway_dense" in out and "navtest-mini      32 scenes" in out


def test_output_into_a_closed_pipe_ends_quietly():
    command = "simdrive scenarios list | head -n 1; simdrive bench --help"
    result = subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True, text=True,
                            env={**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"})
    assert result.returncode == 0 and "Traceback" not in result.stderr and result.stdout.startswith("families:")
    assert "usage: simdrive bench traffic" in result.stdout


def test_scenarios_show_takes_a_split_or_family_file(tmp_path, capsys):
    import simdrive.scenarios as scenarios

    from simdrive.cli import main

    split = tmp_path / "two.toml"
    split.write_text('name = "two"\ndescription = "two scenes"\n[[scenes]]\nfamily = "merge"\nfirst_seed = 5\n'
                     'count = 2\n')
    assert main(["scenarios", "show", str(split)]) == 0
    assert capsys.readouterr().out.split() == ["two:", "two", "scenes", "merge-000005", "merge-000006"]
    family = Path(str(scenarios._data_dir("families"))) / "merge.toml"
    assert main(["scenarios", "show", str(family)]) == 0
    assert '"name": "merge"' in capsys.readouterr().out
