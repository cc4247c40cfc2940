"""``hrn validate`` and ``hrn run`` as a user runs them: real processes, real files."""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.cli import main
from server.conformance import RULES
from server.scenario import Scenario
from server.simulation import columns
from tests.peers.plants import Lab, lab
from tests.servers import free_port, write_fast

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


def hrn(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_validate_ok_prints_a_summary() -> None:
    res = hrn("validate", str(SCENARIOS / "paper-delay.toml"))
    assert res.returncode == 0, res.stderr
    assert "ok" in res.stdout and "scattering, T = 0.5 s" in res.stdout


def test_validate_bad_file_lists_every_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[graph]\na = -1\n[channel]\nkind = "fast"\n[robots]\ncuont = 3\n')
    res = hrn("validate", str(bad))
    assert res.returncode == 1
    for text in ("graph.a: must be > 0", "channel.kind: must be one of", "robots.cuont"):
        assert text in res.stderr
    assert res.stdout == ""


def test_validate_with_overrides() -> None:
    res = hrn("validate", str(SCENARIOS / "paper-delay.toml"), "--set", "channel.delay=-2")
    assert res.returncode == 1 and "channel.delay: must be >= 0" in res.stderr
    res = hrn("validate", str(SCENARIOS / "paper-delay.toml"), "--set", "channel.delay=1.0")
    assert res.returncode == 0 and "T = 1.0 s" in res.stdout


def test_run_writes_samples_and_summary(tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = hrn(
        "run",
        str(SCENARIOS / "paper-delay.toml"),
        "--duration",
        "5",
        "--set",
        "sim.plant=kinematic",
        "--operator",
        "proportional:gain=0.5,vmax=0.2",
        "--out",
        str(out),
    )
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""  # no progress bar when piped
    with (out / "samples.csv").open() as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    assert header == columns(6)
    assert len(rows) == 500
    assert float(rows[0][0]) == 0.0 and float(rows[-1][0]) == pytest.approx(4.99)
    summary = json.loads((out / "summary.json").read_text())
    m = summary["metrics"]
    for key in (
        "arrival_time",
        "z_arrival_time",
        "final_max_error",
        "input_integral",
        "input_variation",
        "input_reversals",
        "path_length",
        "contacts",
        "passivity_excess",
    ):
        assert key in m
    assert m["arrival_time"] is None  # 5 s is far too short to arrive
    assert summary["scenario"]["channel"]["delay"] == 0.5
    assert summary["scenario"]["graph"]["edges"][0] == [1, 2]
    assert summary["operator"]["model"] == "proportional"


def test_run_refuses_a_bad_operator(tmp_path: Path) -> None:
    res = hrn(
        "run",
        str(SCENARIOS / "paper-delay.toml"),
        "--operator",
        "proportional:gain=x",
        "--out",
        str(tmp_path),
    )
    assert res.returncode == 1
    assert "operator.gain" in res.stderr
    assert not (tmp_path / "samples.csv").exists()


def test_run_without_out_is_a_usage_error() -> None:
    res = hrn("run", str(SCENARIOS / "paper-delay.toml"))
    assert res.returncode == 2 and "--out" in res.stderr


def test_progress_bar_draws_only_after_a_second(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from server import headless

    now = [100.0]
    monkeypatch.setattr(headless.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    bar = headless._Bar(out, 1000)
    bar.update(100)
    assert out.getvalue() == ""  # a short run prints nothing
    now[0] = 102.0
    bar.update(500)
    bar.close()
    text = out.getvalue()
    assert "50.0%" in text and "2.0s left" in text and text.endswith("\n")


def test_progress_goes_to_a_terminal_only(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from server import headless

    monkeypatch.setattr(headless.sys, "stderr", io.StringIO())
    assert headless.progress_stream() is None


# -- hrn check-driver: the plant conformance check on a scenario's robots ---------------------

OFFSETS = [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]]
ETA0 = np.add([1.0, 1.0], OFFSETS)


def robots_scenario(folder: Path, table: dict[str, Any]) -> Path:
    """Three robots at ETA0 whose ``[driver]`` is ``table``, as a TOML file."""
    data = {
        "name": "lab-robots",
        "robots": {"count": 3, "initial": [1.0, 1.0], "accessible": [2], "offsets": OFFSETS},
        "sim": {"dt": 0.02, "plant": "kinematic"},
        "driver": table,
    }
    path = folder / "lab-robots.toml"
    path.write_text(Scenario.parse(data).to_toml())
    return path


def last_command_is_zero(lb: Lab) -> bool:
    commands = [m for m in lb.peer.received() if m.get("type") == "cmd"]
    return bool(commands) and all(r["vx"] == 0.0 and r["vy"] == 0.0 for r in commands[-1]["robots"])


def test_check_driver_passes_every_rule_on_the_udp_peer(tmp_path: Path) -> None:
    with lab("udp", ETA0) as lb:
        res = hrn("check-driver", str(robots_scenario(tmp_path, lb.table)))
        print(res.stdout)
        assert res.returncode == 0, res.stdout + res.stderr
        for rule in RULES:
            assert f"  pass  {rule} " in res.stdout, rule
        assert "udp driver (commands to 127.0.0.1:" in res.stdout
        assert "every rule passed" in res.stdout
        assert "robots zeroed, link closed" in res.stdout
        assert res.stderr == ""
        # Zero on the way out, and the motions were small (a few mm).
        assert last_command_is_zero(lb)
        eta, _, vel = lb.robots.state()
        assert not vel.any()
        assert np.abs(eta - ETA0).max() < 0.02


def test_check_driver_fails_on_robots_that_slip_naming_the_rule(tmp_path: Path) -> None:
    with lab("udp", ETA0) as lb:
        real = lb.robots.set_world

        def slipping(i: int, vx: float, vy: float) -> None:
            real(i, 0.5 * vx, 0.5 * vy)  # the wheels slip: half the commanded motion

        lb.robots.set_world = slipping  # type: ignore[method-assign]
        path = robots_scenario(tmp_path, lb.table)
        res = hrn("check-driver", str(path), "--tolerance", "0.002")
        print(res.stdout)
        assert res.returncode == 1
        assert "  pass  command-untouched " in res.stdout
        assert "  FAIL  free-motion " in res.stdout and "m from eta + dt v" in res.stdout
        assert "  ----  halt " in res.stdout and "not run" in res.stdout
        assert "robots zeroed, link closed" in res.stdout
        assert "error: udp driver (commands to 127.0.0.1:" in res.stderr
        assert "rule 'free-motion' broken" in res.stderr
        assert last_command_is_zero(lb)
        assert not lb.robots.state()[2].any()


def test_check_driver_skips_free_motion_when_a_mirror_driver_gets_no_poses(
    tmp_path: Path,
) -> None:
    with lab("udp", ETA0, mode="mirror") as lb:
        lb.peer.publishing = False  # a world-frame bridge that sends no poses back
        res = hrn("check-driver", str(robots_scenario(tmp_path, lb.table)))
        assert res.returncode == 0, res.stdout + res.stderr
        assert "free motion cannot be measured" in res.stdout
        assert "  skip  free-motion " in res.stdout
        assert "  pass  halt " in res.stdout
        assert "every rule passed (free-motion skipped)" in res.stdout
        assert last_command_is_zero(lb)


def test_check_driver_with_no_robot_answering_names_the_driver_and_address(
    tmp_path: Path,
) -> None:
    port = free_port()
    table = {"kind": "udp", "mode": "closed", "send_port": port, "listen_port": 0}
    res = hrn("check-driver", str(robots_scenario(tmp_path, table)), "--timeout", "1")
    assert res.returncode == 1
    assert f"error: udp driver (commands to 127.0.0.1:{port}, poses on 127.0.0.1:0)" in res.stderr
    assert "not ready after 1 s" in res.stderr
    assert "  pass " not in res.stdout


def test_check_driver_needs_a_driver_table() -> None:
    res = hrn("check-driver", str(SCENARIOS / "paper-delay.toml"))
    assert res.returncode == 1
    assert "has no [driver] table" in res.stderr


# -- the same commands called in the test process (``main``), for mutation testing -------


def test_in_process_validate_prints_each_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_fast(tmp_path)
    assert main(["validate", str(path)]) == 0
    assert capsys.readouterr().out == (
        f"{path}: ok\n"
        "  name        fast\n"
        "  description kinematic ring, a = 2, b = 1, q_r 0.36 m from the start\n"
        "  robots      6, accessible [3, 4]\n"
        "  graph       6 edges, a = 2.0, b = 1.0\n"
        "  channel     scattering, T = 0.1 s, sigma = 1.0, history steady\n"
        "  reference   q_r = [2.3, 1.4], tolerance 0.05 m\n"
        "  sim         dt = 0.01 s, duration 4.0 s, plant kinematic\n"
        "  operator    proportional (gain 3.0, vmax 1.0)\n"
        "  obstacles   0\n"
    )


@pytest.mark.parametrize(
    ("sets", "line"),
    [
        (
            ["reference.motion='steps'", "reference.moves=4", "reference.interval=2.5"],
            "steps, 4 jumps of 0.3-0.5 m every 2.5 s (at rest from 10 s)",
        ),
        (
            ["reference.motion='path'", "reference.points=[[1,1],[2,1]]", "reference.times=[2,7]"],
            "path through 2 points (at rest from 7 s)",
        ),
        (
            ["reference.motion='multisine'", "reference.frequencies=[0.1,0.3]"],
            "multisine, amplitude 0.05 m at 2 frequencies, no rest",
        ),
    ],
)
def test_in_process_validate_says_how_the_reference_moves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], sets: list[str], line: str
) -> None:
    path = write_fast(tmp_path)
    args = [a for kv in sets for a in ("--set", kv)]
    assert main(["validate", str(path), *args]) == 0
    out = capsys.readouterr().out
    assert f"tolerance 0.05 m\n              moves: {line}\n  sim" in out


def test_in_process_validate_shows_the_first_line_of_a_description_or_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    long = tmp_path / "long.toml"
    long.write_text('description = """\nfirst line\nsecond line\n"""\n', encoding="utf-8")
    assert main(["validate", str(long)]) == 0
    assert "  description first line\n  robots" in capsys.readouterr().out
    bare = tmp_path / "bare.toml"
    bare.write_text("[sim]\ndt = 0.01\n", encoding="utf-8")
    assert main(["validate", str(bare), "--set", "channel.delay=0.25"]) == 0
    out = capsys.readouterr().out
    assert "description" not in out and "T = 0.25 s" in out


def test_in_process_a_bad_scenario_is_an_error_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[graph]\na = -1\n", encoding="utf-8")
    assert main(["validate", str(bad)]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("error: ")
    assert "graph.a: must be > 0" in captured.err


def test_in_process_run_writes_its_files_and_says_when_every_robot_arrived(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_fast(tmp_path)
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--set", "reference.tolerance=0.1"]) == 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    arrival = summary["metrics"]["arrival_time"]
    assert arrival is not None
    assert capsys.readouterr().out == (
        f"fast: {summary['ticks']} ticks; every robot within 0.1 m of q_r from "
        f"t = {arrival:.2f} s\n"
        f"  wrote {out / 'samples.csv'} and {out / 'summary.json'}\n"
    )
    assert summary["ticks"] == 400


def test_in_process_run_says_how_far_off_robots_that_did_not_arrive_are(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_fast(tmp_path)
    out = tmp_path / "out"
    args = ["run", str(path), "--out", str(out), "--duration", "0.2"]
    assert main([*args, "--operator", "proportional:gain=0.1"]) == 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    m = summary["metrics"]
    assert summary["ticks"] == 20 and summary["operator"]["gain"] == 0.1
    assert capsys.readouterr().out.startswith(
        f"fast: 20 ticks; not every robot reached q_r (max error at the end "
        f"{m['final_max_error']:.3f} m)\n"
    )


def test_in_process_run_with_the_precision_model(tmp_path: Path) -> None:
    path = write_fast(tmp_path)
    out = tmp_path / "out"
    spec = "precision:gain=1.5,reaction_delay=0.1,lead=0.5,lag=0.05,neuromuscular=0.1,remnant=0.01"
    args = ["run", str(path), "--out", str(out), "--duration", "0.5", "--operator", spec]
    assert main(args) == 0
    op = json.loads((out / "summary.json").read_text(encoding="utf-8"))["operator"]
    assert (op["model"], op["gain"], op["lead"], op["lag"]) == ("precision", 1.5, 0.5, 0.05)
    assert (op["neuromuscular"], op["remnant"], op["reaction_delay"]) == (0.1, 0.01, 0.1)


def test_in_process_run_of_a_driver_scenario_without_its_robots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A [driver] scenario runs on its robots unless --no-driver: then it is simulated.
    path = write_fast(tmp_path, driver={"kind": "udp", "mode": "closed"})
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--duration", "0.1", "--no-driver"]) == 0
    assert "fast: 10 ticks" in capsys.readouterr().out
    assert (out / "samples.csv").is_file()


def test_in_process_run_reports_robots_that_do_not_answer(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from server import headless
    from server.drivers.session import DriverUnavailable

    def unreachable(*args: object, **kw: object) -> None:
        assert kw["robots"] is True and kw["duration"] == 0.1
        raise DriverUnavailable("udp driver (commands to 127.0.0.1:9870): no pose in 5 s")

    monkeypatch.setattr(headless, "run_to", unreachable)
    path = write_fast(tmp_path, driver={"kind": "udp", "mode": "closed"})
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--duration", "0.1"]) == 1
    assert capsys.readouterr().err == (
        "error: udp driver (commands to 127.0.0.1:9870): no pose in 5 s\n"
    )


def test_in_process_an_interrupted_run_exits_130(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from server import headless

    def interrupted(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(headless, "run_to", interrupted)
    assert main(["run", str(write_fast(tmp_path)), "--out", str(tmp_path / "o")]) == 130


#: Every hrn command (the README's and docs/server.md's list).
COMMANDS = (
    "validate",
    "run",
    "serve",
    "operate",
    "plot",
    "analyze",
    "sweep",
    "check-driver",
    "study",
)


def test_in_process_every_command_is_offered(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as usage:
        main(["--help"])
    assert usage.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: hrn ")
    for name in COMMANDS:
        assert name in out
    with pytest.raises(SystemExit) as usage:
        main([])
    assert usage.value.code == 2
    with pytest.raises(SystemExit) as usage:
        main(["run", str(SCENARIOS / "paper-delay.toml")])
    assert usage.value.code == 2 and "--out" in capsys.readouterr().err


def test_in_process_help_describes_each_command_and_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from server.cli import build_parser

    with pytest.raises(SystemExit):
        main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "hrn-testbed: human-robot networks with communication delays" in out
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert set(helps) == set(COMMANDS)
    assert all(helps.values()), helps
    for name in ("validate", "run"):
        for action in sub.choices[name]._actions:
            assert action.help, (name, action.dest)
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--operator MODEL operator model, e.g. proportional:gain=0.5" in out
    for key in ("reaction_delay", "lead", "lag", "neuromuscular", "remnant", "noise"):
        assert key in out


def test_in_process_no_command_is_a_usage_error_naming_what_is_missing(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as usage:
        main([])
    assert usage.value.code == 2
    assert "the following arguments are required: command" in capsys.readouterr().err


def test_in_process_validate_lists_the_link_keys_a_scenario_sets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "links.toml"
    path.write_text(
        '[channel]\nkind = "scattering"\nloss = 0.1\npolicy = "passive-hold"\n'
        'delay_model = "steps"\ndelay_steps = [[0, 0.1], [1, 0.2], [2, 0.1], [3, 0.2], [4, 0.1]]\n'
        "[display]\ncommand_delay = 0.2\n",
        encoding="utf-8",
    )
    assert main(["validate", str(path)]) == 0
    out = capsys.readouterr().out
    assert (
        "  links       delay_model = steps, delay_steps = [5 rows], loss = 0.1, "
        "policy = passive-hold\n  human links command_delay = 0.2\n  reference" in out
    )
    short = tmp_path / "short.toml"
    short.write_text(
        '[channel]\nkind = "scattering"\ndelay_model = "steps"\n'
        "delay_steps = [[0, 0.1], [1, 0.2], [2, 0.1], [3, 0.2]]\n",
        encoding="utf-8",
    )
    assert main(["validate", str(short)]) == 0
    out = capsys.readouterr().out
    assert "delay_steps = [[0.0, 0.1], [1.0, 0.2], [2.0, 0.1], [3.0, 0.2]]\n  reference" in out
    assert "human links" not in out
