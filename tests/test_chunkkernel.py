"""A link schedule's compiled chunk loops (server/chunkkernel.py) against numpy's code, the
reference: the same offsets, draws, loss chains and chunks to the bit; and the check that
numba's Generator draws are numpy's, on which the drawing loops depend.

The comparisons need numba (the ``numba`` extra, which the test extras install): without
it they skip, saying so.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server import arrivalkernel, chunkkernel, delays, links
from server.arrivalkernel import KERNEL_ENV
from server.scenario import Scenario
from tests.test_batchkernel import needs_numba


@needs_numba
def test_the_compiled_arrival_offsets_are_numpys_at_least_one_tick() -> None:
    """``arrival_offsets`` against numpy's ``arrivals_of``, to the bit, on delays from 0 to
    3 ticks: under 1.5 ticks the offset is 1 tick (rint, floored at one), the time within
    the tick clipped to [0, top]."""
    dt = 0.01
    top = float(np.nextafter(dt, 0.0))
    rng = np.random.default_rng(9)
    delay = np.concatenate([np.linspace(0.0, 3 * dt, 61), rng.uniform(0, 2 * dt, 139)])
    delay = delay.reshape(8, 25)
    loop = arrivalkernel.loops()["arrival_offsets"]
    want = delays.arrivals_of(delay.copy(), dt, top)
    got = delays.arrivals_of(delay.copy(), dt, top, loop)
    for x, y in zip(got, want, strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
    assert (got[0][delay < 1.49 * dt] == 1).all() and (got[0][delay > 1.51 * dt] >= 2).all()
    assert got[1].min() == 0.0 and got[1].max() == top


def both_schedules(channel: dict[str, Any], seed: int) -> tuple[links.Schedule, links.Schedule]:
    """The same schedule of 5 robots (scattering at 0.5 s plus ``channel``) by the compiled
    kernel and by numpy."""
    s = Scenario.parse(
        {"robots": {"count": 5}, "channel": {"kind": "scattering", "delay": 0.5, **channel}}
    )
    spec = links.LinkSpec.for_channel(s)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(KERNEL_ENV, "numba")
        fast = links.Schedule(spec, s.sim.dt, np.random.SeedSequence(seed))
        mp.setenv(KERNEL_ENV, "numpy")
        slow = links.Schedule(spec, s.sim.dt, np.random.SeedSequence(seed))
    return fast, slow


@needs_numba
@pytest.mark.parametrize(
    "channel",
    [
        {"delay_model": "uniform", "delay_min": 0.003, "delay_max": 0.7, "jitter": 0.02},
        {"delay_model": "random-walk", "delay_min": 0.3, "delay_max": 0.7, "loss": 0.3},
        {"jitter": 0.05, "delay": 0.02, "send_every": 2},
        {"delay_model": "uniform", "delay_min": 0.003, "delay_max": 0.7},
        {
            "delay_model": "steps",
            "delay_steps": [[0.0, 0.003], [3.0, 0.5], [7.0, 0.2]],
            "loss": 0.2,
            "loss_burst": 3.0,
        },
    ],
)
def test_a_schedules_chunks_are_the_same_either_way(channel: dict[str, Any]) -> None:
    """The compiled chunk arithmetic (rint, the floor of one tick, the clip below h)
    against numpy's, to the bit, over chunks with delays below a tick."""
    fast, slow = both_schedules(channel, 11)
    assert (fast.kernel, slow.kernel) == ("numba", "numpy")
    for k0 in (0, fast.chunk - 3, 5 * fast.chunk + 1):
        for x, y in zip(fast.block(k0, 9), slow.block(k0, 9), strict=True):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes()


@needs_numba
@pytest.mark.parametrize("normal", [True, False])
def test_the_compiled_chunk_draws_are_numpys_generator_draws_to_the_bit(normal: bool) -> None:
    """The compiled ``affine_arrivals`` draws on the Generator itself (numba's own
    standard_normal and random, on the same bit generator): a chunk of 2,000,000 draws,
    some hundreds through the ziggurat's tails, against numpy's, to the bit, the
    arithmetic vectorized (its rows apart from the draws), and as many draws taken."""
    shape, dt = (1024, 2000), 0.01
    top = float(np.nextafter(dt, 0.0))
    scale = np.linspace(0.0, 0.05, shape[1])
    shift = np.linspace(0.0, 0.7, shape[1])[None, :]
    a, b = (np.random.Generator(np.random.PCG64(77)) for _ in range(2))
    draws = delays.truncated_normal(b, shape) if normal else b.random(shape)
    t_j = draws * scale
    t_j += shift
    want = delays.arrivals_of(t_j, dt, top)
    loop = arrivalkernel.loops()["affine_arrivals"]
    got = delays.affine_arrivals(a, normal, shape, scale, shift, dt, top, loop)
    for x, y in zip(got, want, strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
    assert a.random() == b.random()


@needs_numba
def test_the_compiled_loss_chain_carries_numpys_state_into_the_next_chunk() -> None:
    """A chunk ends on a tick where lanes of send_every 2 and 3 send nothing: each lane's
    state there is that of its last message (flipped once a message since its last
    refresh, not once a tick), carried into the next chunk; the compiled loss chain
    against numpy's over four chunks read in order, every lane's end state too."""
    channel = {"loss": 0.5, "loss_burst": 1.5, "send_every": [1, 2, 3, 2, 1]}  # flips
    fast, slow = both_schedules(channel, 12)
    assert fast._losses._loop is not None and fast._losses._flips
    assert fast.chunk % 6 == 4  # the chunks' last ticks: unsent on the lanes of 2 and 3
    for k0 in range(0, 4 * fast.chunk, 40):
        for x, y in zip(fast.block(k0, 40), slow.block(k0, 40), strict=True):
            assert x.tobytes() == y.tobytes(), k0
        assert fast._losses._end.tolist() == slow._losses._end.tolist(), k0


def test_draws_agree_only_with_numpys_own_draws_and_state() -> None:
    """``draws_agree`` passes numpy's own draws row by row (``draw_rows`` as Python), and
    fails a draw one bit off, a uniform for a normal, or one that takes a draw more."""

    def off_by_a_bit(rng: np.random.Generator, normal: bool, out: Any) -> None:
        chunkkernel.draw_rows(rng, normal, out)
        out[7, 11] = np.nextafter(out[7, 11], np.inf)

    def uniforms(rng: np.random.Generator, normal: bool, out: Any) -> None:
        chunkkernel.draw_rows(rng, False, out)

    def one_more(rng: np.random.Generator, normal: bool, out: Any) -> None:
        chunkkernel.draw_rows(rng, normal, out)
        if not normal:
            rng.random()

    assert chunkkernel.draws_agree(chunkkernel.draw_rows)
    assert chunkkernel.draws_agree(chunkkernel.draw_rows, seed=5, rows=3)
    for bad in (off_by_a_bit, uniforms, one_more):
        assert not chunkkernel.draws_agree(bad)


@needs_numba
def test_numbas_draws_are_numpys_here_and_the_drawing_loops_are_taken() -> None:
    compiled = arrivalkernel.loops()
    assert chunkkernel.draws_agree(compiled["draw_rows"])
    for name in chunkkernel.DRAWING:
        assert arrivalkernel.loop(name, "numba") is compiled[name]
