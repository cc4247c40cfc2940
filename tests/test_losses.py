"""The losses of a link schedule's chunks (server/losses.py): any chunk drawn first has the
losses the chunks drawn in order give it (docs/model.md, "Losses": the chain's state at the
tick before a chunk is found without the chunks before it)."""

from __future__ import annotations

import numpy as np
import pytest

from server import links
from server.links import LinkSpec
from server.losses import LOST, Losses
from tests.test_links import scenario

#: Ticks per chunk: small, so that a lane's last fresh draw and its flips since lie many
#: chunks back.
CHUNK = 8
#: One lane each (both directions of an edge alike) of: chains that flip (lam < 0) with
#: rare fresh draws, every tick and every other; a chain whose few messages are each the
#: only one of their chunk (every 9 ticks: some chunks send nothing, some only at their
#: first or last tick); bursts far longer than a chunk; a flipping chain every 3 ticks;
#: independent losses.
CHANNEL = {
    "loss": [0.5, 0.5, 0.3, 0.3, 0.4, 0.2],
    "loss_burst": [1.01, 1.01, 3.0, 400.0, 1.2, 1.0],
    "send_every": [1, 2, 9, 1, 3, 1],
}
#: Only lanes that send once in 9 ticks (at most once a chunk, none in some), with bursts of
#: 20 messages: a chunk that settles a lane may be the only one sending for many chunks.
SPARSE = {"loss": 0.3, "loss_burst": [20.0, 20.0, 8.0, 20.0, 40.0, 20.0], "send_every": 9}


def lost_by_chunk(losses: Losses, c: int) -> np.ndarray:
    offsets = np.zeros((CHUNK, losses.lanes), dtype=np.int64)
    losses.mark(c, offsets)
    assert set(np.unique(offsets).tolist()) <= {0, LOST}
    lost: np.ndarray = offsets == LOST
    return lost


@pytest.mark.parametrize("sim_seed", [7, 8, 9])
@pytest.mark.parametrize("channel", [CHANNEL, SPARSE], ids=["mixed", "sparse"])
def test_any_chunk_drawn_first_has_the_losses_it_has_in_order(
    channel: dict[str, object], sim_seed: int
) -> None:
    s = scenario(channel, sim={"plant": "kinematic", "dt": 0.01, "seed": sim_seed})
    spec = LinkSpec.for_channel(s)
    seed = links.seed(s, "channel")
    chunks = 48
    ordered = Losses(spec, seed, CHUNK)
    whole = np.concatenate([lost_by_chunk(ordered, c) for c in range(chunks)])
    ticks = np.arange(chunks * CHUNK)[:, None]
    sent = ticks % spec.send_every == 0  # a lane's messages: the rest is unsent
    # the case the test is for: chains whose state is carried across chunks, some lost
    assert whole[sent[:, 0], 0].any() and not whole[sent[:, 0], 0].all()
    for c in range(1, chunks):
        rows = slice(c * CHUNK, (c + 1) * CHUNK)
        alone = lost_by_chunk(Losses(spec, seed, CHUNK), c)
        assert np.array_equal(alone[sent[rows]], whole[rows][sent[rows]]), c


def test_a_chain_starts_in_its_stationary_distribution() -> None:
    """docs/model.md: the chain starts in its stationary distribution, so its first message
    is lost with probability ``loss`` (not the chain's fresh-draw rate rho, nor 1 - loss),
    on chains that flip (lam < 0) sending every tick or every third, and on a chain of
    long bursts. Over 1500 schedules (seeds), 6000 first messages a lane kind."""
    kinds = {"loss": 0.4, "loss_burst": [1.2, 1.2, 1.2, 1.2, 50.0, 50.0]}
    s = scenario({**kinds, "send_every": [1, 1, 3, 3, 1, 1]})
    spec = LinkSpec.for_channel(s)
    first = np.array(
        [
            lost_by_chunk(Losses(spec, np.random.SeedSequence([2027, i]), CHUNK), 0)[0]
            for i in range(1500)
        ]
    )
    n = first.shape[0] * 4  # 4 lanes of each kind: 2 edges, both directions
    sd = np.sqrt(0.4 * 0.6 / n)
    for edges in ([0, 1], [2, 3], [4, 5]):
        lanes = [*edges, *(e + 6 for e in edges)]
        assert abs(first[:, lanes].mean() - 0.4) < 5 * sd, edges


@pytest.mark.parametrize("every", [1, 2, 3])
def test_a_flipping_chain_steps_across_chunk_ends_as_within_them(every: int) -> None:
    """Consecutive messages of a chain are in the same state with probability
    p (1 - b) + (1 - p)(1 - a) (docs/model.md: P(bad -> good) = b, P(good -> bad) = a):
    0.01 for p = 0.5, L = 1.01 (a = b = 0.99), which alternates. Chunks of 8 ticks, so
    that an eighth to three eighths of the pairs straddle a chunk's end (its last ticks unsent ones
    when every > 1)."""
    p, burst = 0.5, 1.01
    s = scenario({"loss": p, "loss_burst": burst, "send_every": every})
    spec = LinkSpec.for_channel(s)
    losses = Losses(spec, links.seed(s, "channel"), CHUNK)
    chunks = 100 * every
    lost = np.concatenate([lost_by_chunk(losses, c) for c in range(chunks)])[::every]
    b = 1 / burst
    a = p * b / (1 - p)
    same = (lost[1:] == lost[:-1]).mean()
    expected = p * (1 - b) + (1 - p) * (1 - a)
    n = (len(lost) - 1) * spec.lanes
    assert abs(same - expected) < 5 * np.sqrt(expected / n)
