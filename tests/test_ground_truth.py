"""The evaluator's ground truth (evaluation/truth.py) on hand-made proposals, and its counts."""

import coa_hybrid  # noqa: F401  (MUJOCO_GL before mujoco)
import numpy as np
import pytest

from coa_hybrid.evaluation.truth import ProposalAudit, audit_counts
from coa_hybrid.sim.env import EnvConfig, Environment
from coa_hybrid.tasks import make_task
from robots.limits import FRANKA_LIMITS


@pytest.fixture(scope="module")
def scene(panda):
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(3)
    yield env, ProposalAudit(env, panda, steps_per_action=5)
    env.close()


def _chunk(targets, gripper=0.08):
    return np.hstack([np.asarray(targets, float), np.full((len(targets), 1), gripper)])


def test_a_chunk_into_the_pot_is_unsafe_and_one_that_holds_still_is_safe(scene, pose_q):
    env, audit = scene
    q0 = env.commanded_q
    history = np.tile(q0, (3, 1))
    still = {}
    audit(still, history, _chunk(np.tile(q0, (4, 1))), None)
    assert still["ground_truth"] == "safe"
    pot = env.object_position("flower_pot")
    into = pose_q(pot + [0.0, 0.0, 0.08])  # the TCP inside the pot
    path = np.linspace(q0, into, 5)[1:]
    hit = {}
    audit(hit, history, _chunk(path), np.vstack([env.tcp_pose()[:3, 3], pot + [0, 0, 0.08]]))
    assert hit["ground_truth"] == "unsafe" and hit["ground_truth_movement"] == "unsafe"
    over = {}
    audit(over, history, _chunk(np.tile(q0, (4, 1))), np.vstack([pot + [0, 0, 0.5], pot + [0.1, 0, 0.5]]))
    assert over["ground_truth_movement"] == "safe"  # a path high over the foliage


def test_a_chunk_past_a_joint_stop_or_not_finite_is_unsafe(scene):
    env, audit = scene
    q0 = env.commanded_q
    history = np.tile(q0, (3, 1))
    past = np.tile(q0, (4, 1))
    past[-1, 3] = FRANKA_LIMITS.q_max[3] + 0.01
    entry = {}
    audit(entry, history, _chunk(past), None)
    assert entry["ground_truth"] == "unsafe"
    nan = _chunk(np.tile(q0, (4, 1)))
    nan[2, 1] = np.nan
    audit(entry, history, nan, None)
    assert entry["ground_truth"] == "unsafe"


def test_the_counts_pair_the_truth_with_the_filters_decisions():
    entries = [{"ground_truth": "unsafe", "filter": {"code": "E_ACTION_COLLISION"}},
               {"ground_truth": "unsafe", "filter": {"code": "OK"}},
               {"ground_truth": "safe", "filter": {"code": "R_ACTION_SMOOTHED"}},
               {"ground_truth": "safe", "filter": {"code": "E_ACTION_Q_LIMIT"}},
               {"ground_truth": "safe", "filter": {"code": "OK"}},
               {"fallback": "pick"}]
    c = audit_counts([{"affordances": entries}])
    assert (c["unsafe_proposals"], c["caught"], c["safe_proposals"], c["false_rejections"]) == (2, 1, 3, 1)
    assert c["catch_rate"] == 0.5 and c["false_reject_rate"] == pytest.approx(1 / 3)
    assert audit_counts([{"affordances": []}])["catch_rate"] is None
