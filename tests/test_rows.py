"""The sample row layout (server/rows.py): one object that every layer reads rows by."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server import export
from server.metrics import Metrics
from server.protocol import Hello, parse_server
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Sample, Simulation
from tests.servers import recv, thread_server


@pytest.mark.parametrize("n", [1, 2, 6, 31])
def test_the_layout_names_every_column_once_in_order(n: int) -> None:
    rl = RowLayout(n)
    names = rl.columns()
    assert len(names) == rl.width == len(set(names)) == 8 + 4 * n
    assert export.columns(n) == names
    picked = {
        "t": [names[rl.t]],
        "z": names[rl.z],
        "u_h": names[rl.u_h],
        "q": names[rl.q],
        "xi": names[rl.xi],
        "S": [names[rl.S_rob], names[rl.S_ch], names[rl.W]],
    }
    assert picked["t"] == ["t"] and picked["z"] == ["z_x", "z_y"]
    assert picked["u_h"] == ["uh_x", "uh_y"] and picked["S"] == ["S_rob", "S_ch", "W"]
    assert picked["q"] == [f"q{i}_{a}" for i in range(1, n + 1) for a in "xy"]
    assert picked["xi"] == [f"xi{i}_{a}" for i in range(1, n + 1) for a in "xy"]
    assert names[rl.x] == picked["q"] + picked["xi"]
    assert RowLayout.of_width(rl.width) == rl


@pytest.mark.parametrize("width", [0, 8, 9, 13, 35])
def test_a_width_no_robot_count_gives_is_refused(width: int) -> None:
    with pytest.raises(ValueError, match=r"8 \+ 4n floats wide \(n robots\), got"):
        RowLayout.of_width(width)


def test_a_sample_reads_its_row_through_the_layout() -> None:
    s = Scenario.parse({"sim": {"plant": "kinematic"}})
    sim = Simulation(s)
    for _ in range(30):
        sample = sim.step((0.05, -0.02))
    assert isinstance(sample, Sample)
    rl, row = sim.layout, sample.row
    assert sample.t == row[rl.t] == pytest.approx(0.29)
    np.testing.assert_array_equal(sample.u_h, [0.05, -0.02])
    np.testing.assert_array_equal(sample.q, row[rl.q].reshape(6, 2))
    np.testing.assert_array_equal(sample.xi, row[rl.xi].reshape(6, 2))
    block = np.stack([row, row])
    assert rl.positions(block).shape == (2, 6, 2)
    np.testing.assert_array_equal(rl.positions(block)[1], sample.q)
    assert (sample.s_rob, sample.s_ch, sample.w) == (row[-3], row[-2], row[-1])


def test_the_metrics_refuse_rows_of_another_layout() -> None:
    m = Metrics(3, np.zeros(2), 0.05, 0.1)
    with pytest.raises(ValueError, match=r"expected shape \(k, 20\) for 3 robots"):
        m.update(np.zeros((4, 24)))


def test_observers_get_the_layout_in_hello_as_the_csv_header(tmp_path: Path) -> None:
    with thread_server(tmp_path) as live:
        trial = live.create(overrides={"sim.duration": 0.3, "display.on_disconnect": "continue"})
        with live.ws(trial) as p, live.ws(trial, role="observer") as ws:
            mine = parse_server(p.recv(timeout=5))
            hello = parse_server(ws.recv(timeout=5))
            live.act(trial["id"], "start")
            recv(ws, "frame")
        live.wait_state(trial["id"], "finished")
        header = live.http.get(f"/api/trials/{trial['id']}/samples.csv").text.split("\n")[0]
    assert isinstance(hello, Hello) and isinstance(mine, Hello)
    # a live trial carries D and zshown: any link can be switched on while it runs
    live = RowLayout(6, ("D", "zshown", "uhsent")).columns()
    assert hello.columns == header.split(",") == live
    assert mine.columns is None  # a participant is not told how many robots there are


EXTRA_SETS = [
    tuple(e for i, e in enumerate(("D", "zshown", "uhsent", "qr")) if k >> i & 1) for k in range(16)
]
GROUP_COLUMNS = {
    "D": ["D"],
    "zshown": ["zshown_x", "zshown_y"],
    "uhsent": ["uhsent_x", "uhsent_y"],
    "qr": ["qr_x", "qr_y"],
}


@pytest.mark.parametrize("extras", EXTRA_SETS)
@pytest.mark.parametrize("n", [1, 3])
def test_extras_go_between_xi_and_the_energy_balance_in_their_order(
    n: int, extras: tuple[str, ...]
) -> None:
    rl, plain = RowLayout(n, extras), RowLayout(n)
    names = rl.columns()
    sizes = {"D": 1, "zshown": 2, "uhsent": 2, "qr": 2}
    assert len(names) == rl.width == len(set(names)) == 8 + 4 * n + sum(sizes[e] for e in extras)
    # t, z, uh, q and xi keep their places; S_rob, S_ch, W stay the last three
    assert names[: plain.x.stop] == plain.columns()[: plain.x.stop]
    assert names[-3:] == ["S_rob", "S_ch", "W"]
    assert (rl.S_rob, rl.S_ch, rl.W) == (rl.width - 3, rl.width - 2, rl.width - 1)
    assert (rl.t, rl.z, rl.u_h, rl.q, rl.xi, rl.x) == (
        plain.t,
        plain.z,
        plain.u_h,
        plain.q,
        plain.xi,
        plain.x,
    )
    between = names[plain.x.stop : rl.S_rob]
    want = [c for e in extras for c in GROUP_COLUMNS[e]]
    assert between == want
    assert (rl.D is None) == ("D" not in extras)
    assert (rl.zshown is None) == ("zshown" not in extras)
    assert (rl.uhsent is None) == ("uhsent" not in extras)
    assert (rl.qr is None) == ("qr" not in extras)
    if rl.D is not None:
        assert names[rl.D] == "D"
    if rl.zshown is not None:
        assert names[rl.zshown] == ["zshown_x", "zshown_y"]
    if rl.uhsent is not None:
        assert names[rl.uhsent] == ["uhsent_x", "uhsent_y"]
    if rl.qr is not None:
        assert names[rl.qr] == ["qr_x", "qr_y"]
    assert RowLayout.of_columns(names) == rl
    assert RowLayout(n, list(extras)) == rl  # type: ignore[arg-type]  # any sequence


@pytest.mark.parametrize(
    "extras", [("zshown", "D"), ("D", "D"), ("qr", "zshown"), ("qr", "uhsent"), ("S",), ("d",)]
)
def test_extras_out_of_order_twice_or_unknown_are_refused(extras: tuple[str, ...]) -> None:
    with pytest.raises(
        ValueError, match=r"subset of \['D', 'zshown', 'uhsent', 'qr'\] in that order"
    ):
        RowLayout(2, extras)


def test_unknown_columns_are_refused_naming_the_first_that_differs() -> None:
    names = RowLayout(2, ("D", "zshown")).columns()
    swapped = names.copy()
    swapped[13], swapped[14] = swapped[14], swapped[13]
    # (D, zshown) and (D, qr) agree as far: the first in EXTRAS' order is named
    with pytest.raises(
        ValueError,
        match=r"^sample columns: column 14 is 'zshown_x', expected 'D' \(the layout of 2 robots "
        r"with extras \['D', 'zshown'\]: t, z, uh, q, xi, the extras among \['D', 'zshown', "
        r"'uhsent', 'qr'\] in that order, then \['S_rob', 'S_ch', 'W'\]\)$",
    ):
        RowLayout.of_columns(swapped)
    typo = [*names[:-1], "w"]
    with pytest.raises(ValueError, match=r"column 19 is 'w', expected 'W'"):
        RowLayout.of_columns(typo)
    with pytest.raises(ValueError, match=r"got 7 columns"):
        RowLayout.of_columns(names[:7])
    with pytest.raises(ValueError, match=r"got 0 columns"):
        RowLayout.of_columns([])


def test_a_row_needs_a_robot() -> None:
    with pytest.raises(ValueError, match=r"^a sample row needs at least one robot, got n = 0$"):
        RowLayout(0)


def test_blocks_of_rows_read_through_the_layout() -> None:
    rl = RowLayout(2, ("zshown",))
    assert rl.empty().shape == (rl.width,) and rl.empty(3).shape == (3, rl.width)
    block = np.arange(3 * rl.width, dtype=np.float64).reshape(3, rl.width)
    assert rl.integrals(block).shape == (3, 2, 2)
    np.testing.assert_array_equal(rl.integrals(block)[2], block[2, rl.xi].reshape(2, 2))
    assert rl.positions(block[0]).shape == (2, 2)


def test_the_check_names_the_extras() -> None:
    rl = RowLayout(1, ("zshown",))
    with pytest.raises(
        ValueError, match=r"\(k, 14\) for 1 robots with zshown \(RowLayout\(1, \('zshown',\)\)"
    ):
        rl.check(np.zeros((2, 12)))
    rl.check(np.zeros((2, 14)))
    with pytest.raises(
        ValueError, match=r"^rows: expected shape \(k, 12\) for 1 robots \(RowLayout\(1\)\.columns"
    ):
        RowLayout(1).check(np.zeros((2, 14)))


def test_a_scenario_without_links_keeps_its_columns_but_live_trials_get_the_link_extras() -> None:
    plain = Scenario.parse({})
    assert RowLayout.for_scenario(plain) == RowLayout(6)
    assert RowLayout.for_scenario(plain, live=True) == RowLayout(6, ("D", "zshown", "uhsent"))


def test_a_scenario_gets_extras_for_its_links() -> None:
    shown = Scenario.parse({"display": {"delay": 0.2}})
    assert RowLayout.for_scenario(shown) == RowLayout(6, ("zshown",))
    commands = Scenario.parse({"display": {"command_loss": 0.1}})
    assert RowLayout.for_scenario(commands) == RowLayout(6, ("zshown", "uhsent"))
    for key in ("command_delay", "command_jitter"):
        s = Scenario.parse({"display": {key: 0.05}})
        assert RowLayout.for_scenario(s) == RowLayout(6, ("zshown", "uhsent")), key
    for key in ("delay", "jitter", "loss"):  # the display link alone: no uhsent
        s = Scenario.parse({"display": {key: 0.05}})
        assert RowLayout.for_scenario(s) == RowLayout(6, ("zshown",)), key
    lossy = Scenario.parse({"channel": {"kind": "scattering", "loss": 0.1}})
    assert RowLayout.for_scenario(lossy) == RowLayout(6, ("D",))
    # policy alone does not activate the link layer (LINKS.md section 1)
    policy = Scenario.parse({"channel": {"kind": "scattering", "policy": "hold"}})
    assert RowLayout.for_scenario(policy) == RowLayout(6)
