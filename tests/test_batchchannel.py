"""The batch's channel (server/batchchannel.py) against server/channel.py, part by part:
each variant's blocks, lines, offsets and history as ``Channel`` builds them, the delay
lines of every length, the tick's mu and S_ch, and a moving reference's supply."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.batchchannel import BatchChannel, VariantChannel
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


def test_the_split_modules_are_re_exported_where_the_batch_finds_them() -> None:
    from server import batchchannel, batchlines, variantchannel

    assert batchchannel.Lines is batchlines.Lines
    assert batchchannel.VariantChannel is variantchannel.VariantChannel
    assert set(batchchannel.__all__) == {"BatchChannel", "Lines", "VariantChannel"}


def test_terms_keep_each_nonzero_coefficient_and_mark_a_one_everywhere() -> None:
    """``_terms``: for each output row the inputs it takes, None for a coefficient of
    exactly 1 in every half-edge and variant (added without a product), none for 0."""
    from server.batchchannel import _terms

    blocks = np.zeros((2, 2, 3, 1, 2))
    blocks[0, 0] = 1.0
    blocks[0, 1] = 2.0  # the same everywhere, but not 1: kept as a coefficient
    blocks[1, 1, 0, 0, 1] = 1.0  # 1 only somewhere: a coefficient
    terms = _terms(blocks)
    assert [[j for j, _ in row] for row in terms] == [[0, 1], [1]]
    assert terms[0][0][1] is None
    two, one_somewhere = terms[0][1][1], terms[1][0][1]
    assert two is not None and two.shape == (3, 2, 2) and (two == 2.0).all()
    assert one_somewhere is not None and one_somewhere.sum() == 2.0  # both columns


@pytest.mark.parametrize("kinds", [[None], [None, None], [None, "c"], ["c", None], ["c", "c"], []])
def test_apply_and_accumulate_sum_coefficient_times_input(kinds: list[str | None]) -> None:
    """``_apply`` writes, ``_accumulate`` adds, the sum over the terms of coefficient
    (None: 1) times the input the term names; no terms write zeros."""
    from server.batchchannel import _accumulate, _apply

    rng = np.random.default_rng(7)
    inputs = tuple(rng.normal(size=(3, 2, 4)) for _ in range(3))
    terms = [
        (j, None if kind is None else rng.normal(size=(3, 2, 4)))
        for j, kind in zip([2, 0], kinds, strict=False)
    ]
    parts = [inputs[j] if c is None else c * inputs[j] for j, c in terms]
    want = np.zeros((3, 2, 4))
    for part in parts:
        want = want + part
    out, tmp = np.full((3, 2, 4), 5.0), np.zeros((3, 2, 4))
    _apply(terms, inputs, out, tmp)
    np.testing.assert_array_equal(out, want)
    for part in parts:  # added in the terms' order
        want = want + part
    _accumulate(terms, inputs, out, tmp)
    np.testing.assert_array_equal(out, want)
    assert all(x is not out for x in inputs) and not np.shares_memory(out, inputs[0])


def test_without_rings_the_compiled_call_gets_empty_arrays_of_the_rings_types() -> None:
    """The compiled channel is handed the rings' four arrays, or (one line length, no
    lines) stand-ins of the same dtypes and leading shapes with nothing in them: a loop
    compiled for one set of types serves both, and there is no block to walk."""
    from server.batch import BatchSimulation

    def channel(delays: list[float]) -> Any:
        ss = [scenario(channel={"delay": d}) for d in delays]
        return BatchSimulation(ss, kernel="numba").channel

    rings = channel([0.02, 0.05])._rings
    assert rings is not None
    real = (rings.store, rings.lines, rings.blocks, rings.cursor)
    for delays in ([0.02, 0.02], [0.0, 0.0]):
        ch = channel(delays)
        assert ch._rings is None
        for stand_in, want in zip(ch._no_rings, real, strict=True):
            assert stand_in.dtype == want.dtype and stand_in.ndim == want.ndim
        _, at, blocks, cursor = ch._no_rings
        assert at.shape == rings.lines.shape  # (2, H, K): the same graph and K
        assert blocks.shape == (3, 0) and cursor.shape == (2, 0)
