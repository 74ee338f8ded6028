"""Config validated as a whole (issue 11 item 6): the rules that span keys, refused by `config check`
and by `run` with the same one line and exit status 2 (before, `config check` passed all of these)."""

from __future__ import annotations

import pytest

from ys3am_edge.cli import main
from ys3am_edge.config import Config, parse_config
from ys3am_edge.config_rules import problems

BAD = [
    ("[bridge.workspace]\nx_min_m = 0.3\nx_max_m = -0.3\n", "bridge.workspace.x_min_m = 0.3 must be below"),
    ("[bridge.workspace]\nz_min_m = -0.5\nz_max_m = -0.5\n", "bridge.workspace.z_min_m = -0.5 must be below"),
    ("[geometry]\nmin_sections = 9\nmax_sections = 5\n", "geometry.min_sections = 9 must be at most"),
    ("[camera]\nreconnect_backoff_s = 9.0\nreconnect_backoff_max_s = 2.0\n",
     "camera.reconnect_backoff_s = 9.0 must be at most camera.reconnect_backoff_max_s = 2.0"),
    ('[camera]\nsource = "recording"\n', "needs camera.recording_path"),
    ("[bridge]\nlink_timeout_s = 0.08\n", "bridge.link_timeout_s = 0.08 must be above"),
    ("[bridge]\nsimulate_controller = false\n", "safety interlock"),
]


@pytest.mark.parametrize("text, needle", BAD)
def test_config_check_and_run_refuse_the_same_way(tmp_path, capsys, text, needle):
    f = tmp_path / "c.toml"
    f.write_text(text)
    assert main(["config", "check", str(f)]) == 2
    check_err = capsys.readouterr().err
    assert main(["run", "--config", str(f), "--duration", "1"]) == 2
    run_err = capsys.readouterr().err
    assert needle in check_err and check_err == run_err and len(check_err.strip().splitlines()) == 1, check_err


def test_every_problem_is_counted_and_the_first_is_named(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("[geometry]\nmin_sections = 9\nmax_sections = 5\n[camera]\nsource = \"recording\"\n")
    assert main(["config", "check", str(f)]) == 2
    assert "(and 1 more problem)" in capsys.readouterr().err


def test_the_defaults_and_the_shipped_configs_are_consistent():
    from pathlib import Path

    from ys3am_edge.config import load_config

    assert problems(Config()) == []
    root = Path(__file__).resolve().parents[1] / "systemd"
    for name in ("harvester.toml", "ys3am-edge.toml"):
        assert problems(load_config(root / name)) == [], name  # load_config would raise, too


def test_equal_ends_are_fine_where_the_rule_is_at_most():
    cfg = parse_config({"geometry": {"min_sections": 6, "max_sections": 6},
                        "camera": {"reconnect_backoff_s": 2.0, "reconnect_backoff_max_s": 2.0}})
    assert cfg.geometry.min_sections == cfg.geometry.max_sections == 6
