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
    assert hello.columns == header.split(",") == RowLayout(6).columns()
    assert mine.columns is None  # a participant is not told how many robots there are
