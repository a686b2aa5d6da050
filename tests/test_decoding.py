import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coa_hybrid.policy.decoding import DECODING_FILE, Decoding, choose_chunk, in_range_mask, load_decoding, save_decoding
from coa_hybrid.errors import ConfigError, UserInputError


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
    with pytest.raises(ConfigError, match="--execute"):
        Decoding(execute=0)
    with pytest.raises(ConfigError, match="--samples"):
        Decoding(samples=0)
    with pytest.raises(ConfigError, match="--in-range chooses among the chunks drawn: it needs --samples 2"):
        Decoding(samples=1, in_range=True)
    with pytest.raises(ConfigError, match="--track must be >= 0"):
        Decoding(track=-1)
    assert Decoding(track=2).to_json() == {"execute": 4, "samples": 1, "track": 2}
    assert "track" not in Decoding().to_json()
    with pytest.raises(ConfigError, match="--ddim-steps must be >= 0"):
        Decoding(ddim_steps=-1)
    assert Decoding(ddim_steps=4).to_json() == {"execute": 4, "samples": 1, "ddim_steps": 4}
    assert "ddim_steps" not in Decoding().to_json()


def test_a_decoding_file_round_trips_and_a_bad_one_is_a_one_line_error(tmp_path):
    assert load_decoding(tmp_path) is None  # none kept
    d = Decoding(execute=2, samples=8, in_range=True)
    assert save_decoding(tmp_path, d) == tmp_path / DECODING_FILE and load_decoding(tmp_path) == d
    assert save_decoding(tmp_path, Decoding(execute=3)) and load_decoding(tmp_path) == Decoding(execute=3)
    d = Decoding(samples=16, in_range=True, track=2)
    assert save_decoding(tmp_path, d) and load_decoding(tmp_path) == d
    d = Decoding(samples=8, in_range=True, ddim_steps=4)
    assert save_decoding(tmp_path, d) and load_decoding(tmp_path) == d
    assert save_decoding(tmp_path, Decoding()) is None and load_decoding(tmp_path) is None  # the default: no file
    for text, says in (("{", "not readable JSON"), ('[4, 16]', "must be a JSON object"),
                       ('{"samples": 16, "temperature": 1}', "must be a JSON object"),
                       ('{"samples": true}', "must be a JSON object"), ('{"in_range": 1, "samples": 4}', "must be"),
                       ('{"samples": 0}', r"--samples must be 1\.\.256"), ('{"samples": 257}', r"--samples must be 1\.\.256"),
                       ('{"in_range": true}', "--in-range chooses"),
                       ('{"track": -2}', "--track must be >= 0"), ('{"track": 1.5}', "must be a JSON object"),
                       ('{"ddim_steps": -1}', "--ddim-steps must be >= 0"), ('{"ddim_steps": 2.0}', "must be a JSON")):
        (tmp_path / DECODING_FILE).write_text(text)
        with pytest.raises(UserInputError, match=says) as exc:
            load_decoding(tmp_path)
        assert str(tmp_path / DECODING_FILE) in str(exc.value) and "\n" not in str(exc.value)


def test_in_range_keeps_the_coherent_chunk_that_stays_inside_the_joint_range():
    lo, hi = np.full(7, -2.9), np.full(7, 2.9)
    chunks = np.zeros((4, 8, 8))
    chunks[0, :, 2], chunks[1, :, 2], chunks[2, :, 2] = 0.5, 0.3, 0.25
    chunks[1, 5, 6] = 2.95  # joint 7 past its stop at step 5 of chunk 1
    chunks[3, :, 0] = -3.0  # joint 1 past its stop throughout
    chunks[..., 7] = 0.08  # the gripper (not a joint) is not range-checked here
    np.testing.assert_array_equal(in_range_mask(chunks, lo, hi), [True, False, True, False])
    planned = chunks[1, :4]  # the plan agrees best with chunk 1, which would leave the range
    allowed = in_range_mask(chunks, lo, hi)
    assert choose_chunk(chunks, planned) == 1
    assert choose_chunk(chunks, planned, allowed) == 2  # the nearest to the plan among those allowed
    assert choose_chunk(chunks, planned, np.zeros(4, bool)) == 1  # none allowed: as without the mask


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (6, 4, 3), elements=st.floats(-1, 1)), arrays(np.bool_, 6), st.booleans())
def test_an_allowed_chunk_is_chosen_whenever_there_is_one(cands, allowed, with_plan):
    k = choose_chunk(cands, cands[0, :2].copy() if with_plan else None, allowed)
    assert allowed[k] or not allowed.any()
    if allowed.any():  # and it is the one the same rule picks among the allowed alone
        idx = np.flatnonzero(allowed)
        assert k == idx[choose_chunk(cands[idx], cands[0, :2].copy() if with_plan else None)]


def test_the_bundle_decides_the_same_with_its_frames_rendered_ahead_or_one_by_one(monkeypatch):
    """`PolicyAgent.render_ahead` (the cameras rasterized side by side, the label camera's depth
    while the policy computes) changes when the frames are read, not what they are: the same
    chunks and chains decision by decision, the depth sensor's noise drawn in the same order."""
    from pathlib import Path

    from coa_hybrid.agents.learned import PolicyAgent
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.report import SafetyReport
    from coa_hybrid.sim.cell import Cell
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.sim.noise import DepthNoise
    from coa_hybrid.tasks import make_task

    lp = load_policy(Path(__file__).resolve().parents[1] / "checkpoints" / "coa_cleantrash")
    assert lp.policy.cfg.head_condition == "chain"  # its head reads the depth
    env = Environment(make_task("CleanTrash", obstacles=True))
    runs = {}
    for ahead in (True, False):
        monkeypatch.setattr(PolicyAgent, "render_ahead", ahead)
        env.reset(5)
        agent = PolicyAgent(Cell(env, env.success, noise=DepthNoise(5)), SafetyReport(run={}), lp,
                            instruction="clean the table", label="trash", time_limit=90.0,
                            decoding=lp.decoding or Decoding())
        runs[ahead] = []
        for _ in range(4):
            d = agent.decide()
            runs[ahead].append((d.actions, repr(d.chain)))
            agent.send_chunk(d.actions)
    env.close()
    for (a, chain_a), (b, chain_b) in zip(runs[True], runs[False]):
        np.testing.assert_array_equal(a, b)
        assert chain_a == chain_b
