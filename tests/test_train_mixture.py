"""MixtureSampler: dataset weights, determinism, disjoint ranks, resume."""

import numpy as np

from train.data import MixtureSampler


def test_weights_determinism_and_rank_slices():
    sizes, weights = [100, 900], [3.0, 1.0]  # the small dataset drawn 3x as often as the large one
    s = MixtureSampler(sizes, weights, seed=4)
    order = np.array(list(s))
    assert len(order) == 1000
    share_small = np.mean(order < 100)
    assert abs(share_small - 0.75) < 0.05  # by weight, not by size (size alone would give 0.10)
    assert np.all(np.bincount(order[order < 100], minlength=100) >= 5)  # cycles through all its windows
    assert list(MixtureSampler(sizes, weights, seed=4)) == list(order)
    assert list(MixtureSampler(sizes, weights, seed=5)) != list(order)
    ranks = [list(MixtureSampler(sizes, weights, seed=4, rank=r, world_size=2)) for r in range(2)]
    assert ranks[0] + ranks[1] != [] and sorted(ranks[0] + ranks[1]) == sorted(order.tolist())
    assert ranks[0] == order[0::2].tolist()


def test_resume_continues_the_order():
    a = MixtureSampler([10, 30], [1.0, 1.0], seed=1)
    full = list(a)
    a.advance(17)
    b = MixtureSampler([10, 30], [1.0, 1.0], seed=0)
    b.load_state_dict(a.state_dict())
    assert list(b) == full[17:]
