"""The batch's channel (server/batchchannel.py) against server/channel.py, part by part:
each variant's blocks, lines, offsets and history as ``Channel`` builds them, the delay
lines of every length, the tick's mu and S_ch, and a moving reference's supply."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.batchchannel import BatchChannel, Lines, VariantChannel
from server.channel import Channel
from server.network import Network
from server.scenario import Scenario


def close(got: Any, want: Any) -> None:
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def scenario(**over: Any) -> Scenario:
    return Scenario.parse({"sim": {"plant": "kinematic"}, **over})


def single(s: Scenario) -> tuple[Network, Channel, np.ndarray]:
    net = Network.from_scenario(s)
    x0 = np.zeros((2 * net.n, 2))
    x0[: net.n] = s.initial_list()
    ch = s.channel
    q_r = np.array(s.reference.position, dtype=np.float64)
    c = Channel(
        net, ch.kind, np.array(s.per_edge(ch.delay)), ch.sigma, ch.history, s.sim.dt, x0, q_r
    )
    return net, c, x0


CASES: list[dict[str, Any]] = [
    {},
    {"channel": {"kind": "delayed", "delay": [0.0, 0.03, 0.01, 0.0, 0.05, 0.02]}},
    {"channel": {"kind": "direct", "delay": 0}},
    {"channel": {"delay": [0.0, 0.04, 0.01, 0.0, 0.05, 0.02], "sigma": 2.5}},
    {"channel": {"delay": 0.03, "history": "zero"}, "graph": {"a": [0.1, 1, 2, 0.3, 0.5, 3]}},
    {"channel": {"delay": 0.0}},
    {"robots": {"count": 3, "accessible": [2], "initial": [[1, 1], [2, 1], [1.5, 2]]}},
]


@pytest.mark.parametrize("over", CASES)
def test_a_variant_is_built_as_the_channel_builds_it(over: dict[str, Any]) -> None:
    s = scenario(**over)
    net, ch, x0 = single(s)
    v = VariantChannel.of(s, net, x0, linked=False)
    h = 2 * net.n_edges
    assert v.ticks.tolist() == ch._ticks.tolist()
    close(v.c_dir, ch._c_dir[:h, 0])
    assert v.energetic == (s.channel.kind == "scattering" and bool(ch._depth))
    if ch._depth:
        want = ch._history_messages(x0).reshape(2, h, 2)
        close(v.history, want)
    else:
        assert not v.history.any()


def test_a_linked_variant_has_a_line_on_every_edge() -> None:
    s = scenario(channel={"delay": [0.0, 0.04, 0.0, 0.0, 0.05, 0.0], "jitter": 0.01})
    net, _, x0 = single(scenario(channel={"delay": 0.0}))
    v = VariantChannel.of(s, net, x0, linked=True)
    assert v.ticks.tolist() == [1, 4, 1, 1, 5, 1] * 2
    assert v.energetic and (v.c_dir != 0).all()


@pytest.mark.parametrize(
    "cases", [CASES[:-1], CASES[:1] * 3, [CASES[1], CASES[2]], [CASES[3], CASES[4], CASES[5]]]
)
def test_a_tick_of_the_batch_is_each_channels_tick(cases: list[dict[str, Any]]) -> None:
    """mu (rows n..2n-1 of B V less xi: h mu^xi) and S_ch, every tick, against
    ``Channel.couple`` of each variant (the state moved by the same rule in both)."""
    ss = [scenario(**c) for c in cases]
    singles = [single(s) for s in ss]
    net = singles[0][0]
    variants = [
        VariantChannel.of(s, sn, x0, False) for s, (sn, _, x0) in zip(ss, singles, strict=True)
    ]
    n, kk = net.n, len(ss)
    x = np.stack([x0.reshape(2, n, 2) for _, _, x0 in singles], axis=-1)
    q_r = np.stack([c.q_r for _, c, _ in singles], axis=-1)
    batch = BatchChannel(net, variants, x, q_r, 0.01, [None] * kk)
    close(batch.wave, [c.wave_energy for _, c, _ in singles])
    rng = np.random.default_rng(3)
    for _ in range(12):
        u = rng.normal(0.0, 0.05, (kk, 2))
        batch.couple()
        for i, (_, c, _) in enumerate(singles):
            c.u_h[:] = u[i]
            out = c.couple()
            close(batch.mu[0, :, :, i], out[:n] - net.delta[:, None] * u[i])
            close(batch.mu[1, :, :, i], out[n : 2 * n] - c.state[n:])
            close(batch.wave[i], c.wave_energy)
            # the same next state for both
            step = 0.01 * rng.normal(0.0, 0.1, (2 * n, 2))
            c.state[:] += step
            x[:, :, :, i] += step.reshape(2, n, 2)


def test_a_moving_reference_changes_s_ch_as_the_channel_says() -> None:
    cases = [CASES[0], CASES[3], CASES[1]]
    ss = [scenario(**c) for c in cases]
    singles = [single(s) for s in ss]
    net = singles[0][0]
    variants = [
        VariantChannel.of(s, sn, x0, False) for s, (sn, _, x0) in zip(ss, singles, strict=True)
    ]
    n = net.n
    x = np.stack([x0.reshape(2, n, 2) for _, _, x0 in singles], axis=-1)
    q_r = np.stack([c.q_r for _, c, _ in singles], axis=-1)
    batch = BatchChannel(net, variants, x, q_r, 0.01, [None] * 3)
    rng = np.random.default_rng(5)
    for tick in range(15):
        batch.couple()
        for _, c, _ in singles:
            c.couple()
        if tick % 4 == 1:
            new = batch.q_r + rng.normal(0.0, 0.2, (2, 3))
            got = batch.move_reference(new)
            want = [c.move_reference(new[:, i]) for i, (_, c, _) in enumerate(singles)]
            close(got, want)
            assert want[0] != 0.0 and want[2] == 0.0  # scattering only
            close(batch.wave, [c.wave_energy for _, c, _ in singles])
            close(batch.q_r, new)


# -- the delay lines -----------------------------------------------------------------------


@pytest.mark.parametrize("ticks", [[3, 3, 3, 3], [1, 2, 5, 3, 5, 1, 4], [7], [1, 1, 2]])
def test_each_line_gives_what_was_sent_its_own_length_ago(ticks: list[int]) -> None:
    d = np.array(ticks, dtype=np.int64)
    history = np.arange(len(d), dtype=np.float64) - 100.0
    lines = Lines(d, history, (len(d),))
    assert lines.uniform == (len(set(ticks)) == 1)
    out = np.zeros(len(d))
    for t in range(20):
        lines.read(out)
        want = np.where(t < d, history, 10.0 * (t - d) + np.arange(len(d)))
        np.testing.assert_array_equal(out, want)
        lines.write(10.0 * t + np.arange(len(d), dtype=np.float64))


def test_uniform_lines_are_read_and_rewritten_in_place() -> None:
    lines = Lines(np.full(6, 2, dtype=np.int64), np.full(6, -1.0), (2, 3))
    for t in range(6):
        slot = lines.slot()
        assert slot.shape == (2, 3)
        want = -1.0 if t < 2 else float(t - 2)
        np.testing.assert_array_equal(slot, np.full((2, 3), want))
        slot[:] = float(t)
        lines.advance()


def test_no_line_is_a_line_of_one_slot_nobody_needs() -> None:
    lines = Lines(np.array([0, 2], dtype=np.int64), np.array([5.0, 6.0]), (2,))
    out = np.zeros(2)
    for t in range(4):
        lines.read(out)
        assert out[1] == (6.0 if t < 2 else t - 2)
        lines.write(np.array([float(t), float(t)]))
