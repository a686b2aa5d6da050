"""The chain head's locator: attention soft-argmax finds a point it was trained to find."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.locator import PointLocator


def _images(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Dark 32x32 frames with one bright 3x3 square at a random place, and its centre in [0, 1]."""
    img = torch.rand(n, 3, 32, 32, generator=g) * 0.2
    xy = torch.randint(2, 30, (n, 2), generator=g)
    for i, (x, y) in enumerate(xy.tolist()):
        img[i, :, y - 1: y + 2, x - 1: x + 2] = 1.0
    return img, (xy.float() + 0.5) / 32


@pytest.mark.parametrize("window", [0, 2])
def test_locator_learns_to_point_at_a_small_object(window):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    loc = PointLocator(32, (8, 16), 32, 8, 1, window=window)
    opt = torch.optim.Adam(loc.parameters(), lr=3e-3)
    tokens, ctx = torch.zeros(32, 4, 32), torch.zeros(32, 8)
    test_img, test_xy = _images(64, torch.Generator().manual_seed(99))
    with torch.no_grad():
        before = float((loc(test_img, tokens[:1].expand(64, -1, -1), ctx[:1].expand(64, -1))[0][:, 0] - test_xy).abs().mean())
    for _ in range(200):
        img, xy = _images(32, g)
        pts, logits = loc(img, tokens, ctx)
        loss = (pts[:, 0] - xy).abs().mean() + 0.1 * torch.nn.functional.cross_entropy(logits[:, 0], loc.cell_index(xy))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pts, _ = loc(test_img, tokens[:1].expand(64, -1, -1), ctx[:1].expand(64, -1))
    err = (pts[:, 0] - test_xy).abs().mean(0) * 32  # pixels
    assert before * 32 > 5.0  # untrained it points at the middle of the frame
    assert float(err.max()) < 1.5, err


def test_cell_index_clamps_points_off_the_frame():
    loc = PointLocator(32, (8, 16), 16, 4, 1)  # an 8x8 grid
    idx = loc.cell_index(torch.tensor([[0.0, 0.0], [0.999, 0.999], [-0.5, 2.0], [0.5, 0.26]]))
    assert idx.tolist() == [0, 63, 56, 2 * 8 + 4]


def test_window_keeps_the_stronger_of_two_places():
    """Two plausible cells: over the whole grid the point lands between them, on neither;
    with a window it lands on the stronger one."""
    whole, windowed = PointLocator(32, (8, 16), 16, 4, 1), PointLocator(32, (8, 16), 16, 4, 1, window=1)
    logits = torch.full((1, 1, 64), -20.0)
    logits[0, 0, 1 * 8 + 1] = 5.0  # cell (row 1, col 1): centre (0.1875, 0.1875)
    logits[0, 0, 6 * 8 + 6] = 4.5  # cell (row 6, col 6): centre (0.8125, 0.8125)
    p_whole = torch.softmax(whole._windowed(logits), -1) @ whole.cells
    p_win = torch.softmax(windowed._windowed(logits), -1) @ windowed.cells
    assert 0.35 < float(p_whole[0, 0, 0]) < 0.65  # between the two
    assert torch.allclose(p_win[0, 0], torch.tensor([0.1875, 0.1875]), atol=1e-4)  # on the stronger


def test_window_is_the_whole_grid_when_it_covers_it():
    loc = PointLocator(32, (8, 16), 16, 4, 1, window=8)
    logits = torch.randn(2, 3, 64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(loc._windowed(logits), logits)


@pytest.mark.parametrize("window", [0, 2])
def test_anchored_points_take_the_mode_near_the_anchor(window):
    """Two places for a point (two pieces of trash): anchored, it takes the one near point 0 (the
    object) though the other is stronger; unanchored, the stronger one."""
    loc = PointLocator(64, (8, 16), 8, 8, 3, window=window, anchored=(1,), anchor_radius=2)
    free = PointLocator(64, (8, 16), 8, 8, 3, window=2)
    g = loc.grid  # 16 cells a side
    logits = torch.full((1, 3, g * g), -30.0)
    near, far = 3 * g + 3, 10 * g + 12  # cells (row 3, col 3) and (row 10, col 12)
    logits[0, 0, 4 * g + 4] = 5.0  # the anchor, one cell from `near`
    for p in (1, 2):
        logits[0, p, near], logits[0, p, far] = 4.0, 4.5  # the far mode is the stronger one
    centre = lambda idx: torch.tensor([(idx % g + 0.5) / g, (idx // g + 0.5) / g])  # noqa: E731
    for m, expect in ((loc, [near, far]), (free, [far, far])):
        pts = torch.softmax(m._windowed(logits), -1) @ m.cells
        for p, cell in zip((1, 2), expect):  # point 2 is not anchored: it keeps the stronger mode
            if m is loc and p == 2 and not window:
                continue  # over the whole grid an unanchored point averages both modes
            torch.testing.assert_close(pts[0, p], centre(cell), atol=0.02, rtol=0)
    with pytest.raises(ValueError, match="anchored points"):
        PointLocator(32, (8, 16), 8, 8, 3, anchored=(0,), anchor_radius=2)


def _cell_centre(loc: PointLocator, idx: int) -> torch.Tensor:
    g = loc.grid
    return torch.tensor([(idx % g + 0.5) / g, (idx // g + 0.5) / g])


@pytest.mark.parametrize("window", [0, 2])
def test_tracked_points_stay_near_where_they_were(window):
    """Two places for the object (two pieces of trash, or the gripper low over the table): tracked,
    the first points take the one near the previous decision's though the other is stronger; the
    points after them are not tracked; the logits returned are the model's, unmasked."""
    torch.manual_seed(0)
    loc = PointLocator(64, (8, 16), 8, 8, 3, window=window).eval()
    g = loc.grid  # 16 cells a side
    frame, tokens, context = torch.rand(1, 3, 64, 64), torch.randn(1, 4, 8), torch.randn(1, 8)
    logits = torch.full((1, 3, g * g), -30.0)
    near, far = 3 * g + 3, 10 * g + 12
    logits[0, :, near], logits[0, :, far] = 4.0, 4.5  # the far mode is the stronger one
    previous = torch.stack([_cell_centre(loc, 4 * g + 4)] * 2).unsqueeze(0)  # (1, 2, 2): one cell from `near`
    tracked = torch.softmax(loc._windowed(loc._tracked(logits, previous, 2)), -1) @ loc.cells
    free = torch.softmax(loc._windowed(logits), -1) @ loc.cells
    for p in (0, 1):
        torch.testing.assert_close(tracked[0, p], _cell_centre(loc, near), atol=0.02, rtol=0)
    if window:  # over the whole grid a free point averages both modes
        torch.testing.assert_close(free[0, 0], _cell_centre(loc, far), atol=0.02, rtol=0)
        torch.testing.assert_close(tracked[0, 2], _cell_centre(loc, far), atol=0.02, rtol=0)
    with torch.no_grad():
        pts, raw = loc(frame, tokens, context, track=(previous, 2))
        pts_free, raw_free = loc(frame, tokens, context)
    assert torch.equal(raw, raw_free)  # the loss sees the model's logits, not the tracking mask
    assert torch.equal(pts[0, 2], pts_free[0, 2])  # an untracked point is located as before
    with pytest.raises(ValueError, match="tracking radius"):
        loc._tracked(logits, previous, -1)
    with pytest.raises(ValueError, match="tracking needs 1..3 points"):
        loc._tracked(logits, torch.zeros(1, 4, 2), 1)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(0, 4), st.integers(0, 2))
def test_a_tracked_point_lands_within_the_radius(seed, radius, window):
    """Whatever the logits, a tracked point's cell is within radius + window cells of the tracked
    cell (each axis): the argmax is sought within the radius, the expectation within the window."""
    g_ = torch.Generator().manual_seed(seed)
    loc = PointLocator(64, (8, 16), 8, 8, 2, window=window)
    logits = torch.randn(2, 2, loc.grid ** 2, generator=g_) * 5
    previous = torch.rand(2, 1, 2, generator=g_)
    pts = torch.softmax(loc._windowed(loc._tracked(logits, previous, radius)), -1) @ loc.cells
    cell = lambda p: torch.stack([(p[..., 0] * loc.grid).floor(), (p[..., 1] * loc.grid).floor()], -1)  # noqa: E731
    gap = (cell(pts[:, 0]) - cell(previous[:, 0].clamp(0, 1 - 1e-6))).abs()
    assert torch.all(gap <= radius + window + 1e-6)
