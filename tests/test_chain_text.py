import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coa_hybrid.affordances.types import (AffordanceChain, GraspAffordance, MovementAffordance, ObjectAffordance,
                                   SpatialAffordance)
from coa_hybrid.affordances.text import parse, serialize

coord = st.integers(-50, 600)
point = st.tuples(coord, coord)


@st.composite
def chains(draw):
    obj = None
    if draw(st.booleans()):
        x0, y0 = draw(coord), draw(coord)
        w, h = draw(st.integers(1, 200)), draw(st.integers(1, 200))
        name = draw(st.sampled_from(["trash", "flower pot", "toy car", "cup_2"]))
        obj = ObjectAffordance(name, (x0, y0, x0 + w, y0 + h))
    grasp = GraspAffordance(tuple(draw(st.lists(point, min_size=1, max_size=4)))) if draw(st.booleans()) else None
    spatial = SpatialAffordance(tuple(draw(st.lists(point, min_size=1, max_size=4)))) if draw(st.booleans()) else None
    move = MovementAffordance(tuple(draw(st.lists(point, min_size=2, max_size=10)))) if draw(st.booleans()) else None
    return AffordanceChain("front", obj, grasp, spatial, move)


@settings(max_examples=300, deadline=None)
@given(chains())
def test_parse_inverts_serialize(chain):
    res = parse(serialize(chain))
    assert res.chain == chain
    assert res.ok or chain.empty


@settings(max_examples=500, deadline=None)
@given(st.text())
def test_random_text_never_crashes(text):
    res = parse(text)
    assert isinstance(res.problems, tuple)
    assert isinstance(res.chain, AffordanceChain)


@settings(max_examples=300, deadline=None)
@given(chains(), st.data())
def test_damaged_text_never_crashes_and_garbage_is_reported(chain, data):
    text = serialize(chain)
    if not text:
        return
    i = data.draw(st.integers(0, len(text)))
    j = data.draw(st.integers(i, min(len(text), i + 12)))
    # cutting a piece out never raises, and whatever is read is a valid chain
    cut = parse(text[:i] + text[j:])
    assert isinstance(cut.chain, AffordanceChain)
    # garbage inserted anywhere is always reported, and the rest still parses
    damaged = parse(text[:i] + "]oops" + text[i:])
    assert damaged.problems
    assert sum(damaged.chain.select_mask) >= sum(chain.select_mask) - 1


def test_examples_of_what_a_half_trained_model_says():
    res = parse("object: trash [12, 30, 40]. grasp: [5, 6]")
    assert res.chain.object is None and res.chain.grasp.points == ((5.0, 6.0),)
    assert any("4 numbers" in p for p in res.problems)
    res = parse("movement: [1, 2]")
    assert res.chain.movement is None and any("at least 2" in p for p in res.problems)
    res = parse("")
    assert res.chain.empty and res.problems == ("empty chain text",)
    res = parse("grasp: [1, 2]. grasp: [3, 4]")
    assert res.chain.grasp.points == ((1.0, 2.0),) and any("twice" in p for p in res.problems)
    res = parse("spatial: [500, 20]", width=128, height=128)
    assert res.chain.spatial is not None and any("outside" in p for p in res.problems)


def test_serialize_rejects_names_that_would_not_parse():
    with pytest.raises(ValueError, match="must not contain"):
        serialize(AffordanceChain(object=ObjectAffordance("a.b", (0, 0, 1, 1))))
