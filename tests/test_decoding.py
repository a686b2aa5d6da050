import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coa_hybrid.decoding import Decoding, choose_chunk
from coa_hybrid.errors import UserInputError


def test_the_chunk_coherent_with_the_plan_is_kept():
    rng = np.random.default_rng(0)
    cands = rng.uniform(-1, 1, (6, 8, 8))
    planned = cands[4, :4] + 0.01  # the previous chunk's last 4 actions, as seen now
    assert choose_chunk(cands, planned) == 4
    # only the steps the two chunks share count: the tail of each candidate does not
    cands[4, 4:] = 5.0
    assert choose_chunk(cands, planned) == 4


def test_without_a_plan_the_medoid_is_kept():
    base = np.zeros((8, 8))
    cands = np.stack([base + 0.1, base - 0.1, base + 0.9, base, base + 0.05])
    assert choose_chunk(cands, None) == 4  # the median offset; the outlier (0.9) does not pull it up
    assert choose_chunk(cands[:1], None) == 0 and choose_chunk(cands[:1], base[:2]) == 0


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (5, 8, 3), elements=st.floats(-1, 1)), st.integers(0, 4), st.integers(1, 8))
def test_a_candidate_equal_to_the_plan_is_always_chosen(cands, k, n):
    # ties aside (another candidate identical over the shared steps), the exact match wins
    others = np.delete(cands[:, :n], k, axis=0)
    if np.any(np.all(others == cands[k, :n], axis=(1, 2))):
        return
    assert choose_chunk(cands, cands[k, :n].copy()) == k


def test_decoding_validates():
    assert Decoding() == Decoding(4, 1)
    with pytest.raises(UserInputError, match="--execute"):
        Decoding(execute=0)
    with pytest.raises(UserInputError, match="--samples"):
        Decoding(samples=0)
