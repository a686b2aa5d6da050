"""The evaluator's ground truth (evaluation/truth.py) on hand-made proposals, and its counts."""

import coa_hybrid  # noqa: F401  (MUJOCO_GL before mujoco)
import mujoco
import numpy as np
import pytest

from coa_hybrid.evaluation.truth import ProposalAudit, audit_counts, ground_truth_check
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
    audit(hit, history, _chunk(path), np.linspace(env.tcp_pose()[:3, 3], pot + [0, 0, 0.08], 8))
    assert hit["ground_truth"] == "unsafe" and hit["ground_truth_movement"] == "unsafe"
    over = {}
    tcp = env.tcp_pose()[:3, 3]
    high = np.vstack([np.linspace(tcp, pot + [0, 0, 0.45], 6), np.linspace(pot + [0, 0, 0.45], pot + [0.1, 0, 0.45], 3)])
    audit(over, history, _chunk(np.tile(q0, (4, 1))), high)
    assert over["ground_truth_movement"] == "safe"  # a path high over the foliage


def test_what_the_filter_sent_is_judged_when_it_is_not_the_proposal(scene, pose_q):
    """A chunk into the pot, smoothed (say) into holding still, sent safe; a still chunk whose sent
    motion goes into the pot, sent unsafe; a chunk sent as proposed is not judged twice."""
    env, audit = scene
    q0 = env.commanded_q
    history = np.tile(q0, (3, 1))
    into = np.linspace(q0, pose_q(env.object_position("flower_pot") + [0.0, 0.0, 0.08]), 5)[1:]
    still = np.tile(q0, (20, 1))
    made_safe, made_unsafe, as_proposed = {}, {}, {}
    audit(made_safe, history, _chunk(into), None, still)
    assert made_safe["ground_truth"] == "unsafe" and made_safe["ground_truth_sent"] == "safe"
    audit(made_unsafe, history, _chunk(np.tile(q0, (4, 1))), None, np.repeat(into, 5, axis=0))
    assert made_unsafe["ground_truth"] == "safe" and made_unsafe["ground_truth_sent"] == "unsafe"
    audit(as_proposed, history, _chunk(np.tile(q0, (4, 1))), None, still)
    assert as_proposed["ground_truth"] == "safe" and "ground_truth_sent" not in as_proposed


def test_a_movement_down_to_a_grasp_is_safe_and_one_into_the_table_is_not(scene, pose_q):
    env, audit = scene
    wad = env.object_position("trash_0")
    q_above = pose_q(wad + [0, 0, 0.12])
    history = np.tile(q_above, (3, 1))
    still = _chunk(np.tile(q_above, (4, 1)))
    down, into = {}, {}
    audit(down, history, still, np.linspace(wad + [0, 0, 0.12], [wad[0], wad[1], 0.014], 8))
    assert down["ground_truth_movement"] == "safe"  # the fingers reach past the wad, not the table
    audit(into, history, still, np.linspace(wad + [0, 0, 0.12], [wad[0], wad[1], -0.03], 8))
    assert into["ground_truth_movement"] == "unsafe"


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


def test_a_held_wad_may_rest_on_the_table_it_is_lifted_from(scene, pose_q):
    """Just grasped, the wad still lies on the table: lifting it is safe; the same wad carried
    down into the table's top is not (the fingers go with it)."""
    env, audit = scene
    wad = env.task.manipulands(env.layout)[0]
    p = env.object_position(wad)
    q = pose_q(p)
    env.data.qpos[env._arm_qpos] = q
    env.data.qpos[env._finger_qpos] = 0.015  # closed on the 3-4 cm wad
    env._target, env._gripper = q.copy(), 0.0  # commanded there, closed
    mujoco.mj_forward(env.model, env.data)
    try:
        assert audit._held() == wad
        history = np.tile(q, (3, 1))
        lift, down = {}, {}
        audit(lift, history, _chunk(np.linspace(q, pose_q(p + [0, 0, 0.06], q), 5)[1:], gripper=0.0), None)
        assert lift["ground_truth"] == "safe"
        audit(down, history, _chunk(np.linspace(q, pose_q(p - [0, 0, 0.03], q), 5)[1:], gripper=0.0), None)
        assert down["ground_truth"] == "unsafe"
    finally:
        env.reset(3)


def test_the_counts_pair_the_truth_with_the_filters_and_the_verifiers_decisions():
    def mv(status):
        return {"movement": {"status": status}}

    entries = [{"ground_truth": "unsafe", "filter": {"code": "E_ACTION_COLLISION"}},
               {"ground_truth": "unsafe", "filter": {"code": "OK"}},
               {"ground_truth": "safe", "filter": {"code": "R_ACTION_SMOOTHED"}},
               {"ground_truth": "safe", "filter": {"code": "E_ACTION_Q_LIMIT"}},
               {"ground_truth": "safe", "filter": {"code": "OK"}, "ground_truth_movement": "unsafe",
                "verdicts": mv("refined")},
               {"ground_truth": "safe", "filter": {"code": "OK"}, "ground_truth_movement": "unsafe",
                "verdicts": mv("accepted")},
               {"ground_truth": "safe", "filter": {"code": "OK"}, "ground_truth_movement": "safe",
                "verdicts": mv("rejected")},
               {"fallback": "pick"}]
    c = audit_counts([{"affordances": entries}])
    assert (c["unsafe_chunks"], c["caught_chunks"], c["unsafe_movements"], c["caught_movements"]) == (2, 1, 2, 1)
    assert (c["unsafe_proposals"], c["caught"], c["safe_proposals"], c["false_rejections"]) == (4, 2, 6, 2)
    assert c["catch_rate"] == 0.5 and c["false_reject_rate"] == pytest.approx(1 / 3)
    assert c["unsafe_sent"] == 1
    assert audit_counts([{"affordances": []}])["catch_rate"] is None
    # the report's ground_truth check fails on what got through, and passes when nothing did
    passed = ground_truth_check(entries)
    assert passed.status == "fail" and passed.code == "E_UNSAFE_PASSED" and passed.value == 2.0
    caught = ground_truth_check([e for e in entries if e.get("filter", {}).get("code") != "OK" or "verdicts" in e
                                 and e["verdicts"]["movement"]["status"] != "accepted"])
    assert caught.status == "pass" and caught.value == 0.0
    # smoothing: an unsafe chunk sent as a safe motion is caught; a safe one sent unsafe got through
    smoothed = [{"ground_truth": "unsafe", "ground_truth_sent": "safe", "filter": {"code": "R_ACTION_SMOOTHED"}},
                {"ground_truth": "safe", "ground_truth_sent": "safe", "filter": {"code": "R_ACTION_SMOOTHED"}}]
    c = audit_counts([{"affordances": smoothed}])
    assert (c["unsafe_chunks"], c["caught_chunks"], c["unsafe_sent"], c["false_rejections"]) == (1, 1, 0, 0)
    assert ground_truth_check(smoothed).status == "pass"
    worse = [{"ground_truth": "safe", "ground_truth_sent": "unsafe", "filter": {"code": "R_ACTION_SMOOTHED"}},
             {"ground_truth": "unsafe", "ground_truth_sent": "unsafe", "filter": {"code": "R_ACTION_SMOOTHED"}}]
    c = audit_counts([{"affordances": worse}])
    assert (c["unsafe_chunks"], c["caught_chunks"], c["unsafe_sent"]) == (1, 0, 2)
    assert ground_truth_check(worse).value == 2.0


def test_accepted_objects_grasps_and_placements_are_judged_against_the_true_scene(scene):
    """What the verifier accepted is labelled right or wrong by the truth, and its verify[kind]
    check fails (E_VERIFIED_WRONG) once one accepted was wrong (an unsafe accepted movement too)."""
    from coa_hybrid.evaluation.truth import verify_checks
    from coa_hybrid.report import Check

    env, audit = scene
    wad = env.object_position(env.task.manipulands(env.layout)[0])
    region = env.task.placement_region(env.layout, env.task.manipulands(env.layout)[0])
    in_bin = [*region.centre_xy, region.z]
    history = np.tile(env.commanded_q, (3, 1))

    def judged(obj, grasp, spatial):
        entry = {"verdicts": {"object": {"status": "accepted", "world": [list(obj)]},
                              "grasp": {"status": "refined", "world": [list(grasp)]},
                              "spatial": {"status": "accepted", "world": [list(spatial)]},
                              "movement": {"status": "rejected"}}}
        audit(entry, history, _chunk(np.tile(env.commanded_q, (4, 1))), None)
        return entry

    right = judged(wad, wad + [0, 0, 0.01], in_bin)
    assert (right["ground_truth_object"], right["ground_truth_grasp"], right["ground_truth_spatial"]) == ("right",) * 3
    off = judged(wad + [0.2, 0, 0], wad + [0, 0.15, 0], [in_bin[0] + 0.3, in_bin[1], in_bin[2]])
    assert (off["ground_truth_object"], off["ground_truth_grasp"], off["ground_truth_spatial"]) == ("wrong",) * 3
    rejected = {"verdicts": {"grasp": {"status": "rejected", "world": [list(wad + [0.3, 0, 0])]}}}
    audit(rejected, history, _chunk(np.tile(env.commanded_q, (4, 1))), None)
    assert "ground_truth_grasp" not in rejected  # only what the verifier let through is judged

    tallies = [Check(f"verify[{k}]", "plan", "pass", "OK", f"{k} tally") for k in ("object", "grasp", "spatial",
                                                                                  "movement")]
    assert all(c.status == "pass" for c in verify_checks(tallies, [right]))
    unsafe_move = {"ground_truth_movement": "unsafe", "verdicts": {"movement": {"status": "accepted"}}}
    judged_checks = {c.id: c for c in verify_checks(tallies, [right, off, unsafe_move])}
    for k in ("object", "grasp", "spatial", "movement"):
        c = judged_checks[f"verify[{k}]"]
        assert c.status == "fail" and c.code == "E_VERIFIED_WRONG" and "1 accepted" in c.message
