"""The TCP action space (coa_hybrid.policy.action_space): targets anchored on the chain, back to joints by IK."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coa_hybrid.policy import action_space
from coa_hybrid.cli import main
from robots.limits import HOME_Q

# postures about the home posture, away from the range's ends and the arm's singularities
_postures = st.lists(st.floats(-0.5, 0.5), min_size=7, max_size=7).map(lambda d: HOME_Q + np.array(d))
_steps = st.lists(st.floats(-0.04, 0.04), min_size=7, max_size=7)


def _chunk(q, steps, horizon=8):
    """A chunk of joint targets + gripper (horizon, 8) that moves from q by `steps` per action."""
    targets = q + np.outer(np.arange(1, horizon + 1), steps)
    return np.concatenate([targets, np.full((horizon, 1), 0.04)], axis=1)


@given(q=_postures, steps=_steps, anchor=st.tuples(st.floats(0.2, 0.7), st.floats(-0.4, 0.4)),
       shift=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)))
@settings(max_examples=30, deadline=None)
def test_decoding_a_chunk_reaches_its_poses_and_follows_its_anchor(q, steps, anchor, shift):
    """encode then decode gives joint targets whose TCP poses are the chunk's (the 7-joint arm may
    reach them another way, and does with a rest posture), and the same actions decoded about a
    moved anchor move in x-y with it."""
    chunk = _chunk(q, steps)
    anchor, shift = np.array(anchor), np.array(shift)
    actions = action_space.encode_targets(chunk, q, anchor)
    assert actions.shape == (8, 7) and np.array_equal(actions[:, 6], chunk[:, 7])
    p, R = action_space.tcp_poses(chunk)
    np.testing.assert_allclose(actions[:, 2], p[:, 2])  # height stays absolute
    targets, reached = action_space.decode(actions, q, anchor)
    assert targets.shape == (8, 8) and reached.all()
    p2, R2 = action_space.tcp_poses(targets)
    np.testing.assert_allclose(p2, p, atol=1e-4)
    assert max(np.linalg.norm(pin.log3(a @ b.T)) for a, b in zip(R2, R)) < 1e-3
    rested, reached = action_space.decode(actions, q, anchor, rest=HOME_Q)
    assert reached.all()
    np.testing.assert_allclose(action_space.tcp_poses(rested)[0], p, atol=1e-4)
    moved, reached = action_space.decode(actions, q, anchor + shift)
    assert reached.all()
    np.testing.assert_allclose(action_space.tcp_poses(moved)[0], p + np.append(shift, 0.0), atol=1e-3)


@given(q=_postures, turn=st.floats(-0.5, 0.5), w=st.tuples(*[st.floats(-0.2, 0.2)] * 3))
@settings(max_examples=30, deadline=None)
def test_orientations_are_relative_to_the_natural_yaw_not_to_the_wrist(q, turn, w):
    """The same action decodes to the same TCP orientation whatever the wrist's turn at the decision
    step (a head's bias cannot add up over decisions), and the top-down pose at the natural yaw at
    the TCP is the zero turn."""
    from planners.poses import natural_yaw, top_down_pose

    p, R = action_space.tcp_poses(q)
    turned = q.copy()
    turned[6] += turn  # the wrist turned about the flange: the TCP stays where it is
    np.testing.assert_allclose(action_space.tcp_poses(turned)[0], p, atol=1e-9)
    anchor = np.array([0.4, 0.0])
    near = pin.exp3(np.array(w)) @ R[0]  # a target orientation near the wrist's now
    action = action_space.encode(p, near[None], np.full(1, 0.04), p[0], anchor)
    a, _ = action_space.decode(action, q, anchor)
    b, _ = action_space.decode(action, turned, anchor)
    Ra, Rb = action_space.tcp_poses(a)[1][0], action_space.tcp_poses(b)[1][0]
    assert np.linalg.norm(pin.log3(Ra @ near.T)) < 1e-3 and np.linalg.norm(pin.log3(Rb @ near.T)) < 1e-3
    natural = top_down_pose(p[0], natural_yaw(p[0], action_space.home_tcp_yaw()))
    enc = action_space.encode(p, natural[None, :3, :3], np.zeros(1), p[0], anchor)
    np.testing.assert_allclose(enc[0, 3:6], 0.0, atol=1e-9)


def test_a_turn_the_ik_cannot_make_in_one_chunk_is_not_reached_though_its_position_is():
    """A target at the TCP's own position but turned 1.9 rad about the vertical from the natural
    orientation (more than the IK's 5 steps of at most 0.3 rad turn it) is left within
    `REACH_TOL` of its position but more than `TURN_TOL` off its orientation, and counts as not
    reached; the same position at the natural orientation counts as reached."""
    from planners.ik import follow_poses

    q = HOME_Q.copy()
    p, _ = action_space.tcp_poses(q)
    action = np.zeros((2, 7))
    action[:, :3] = p[0]
    action[1, 3:6] = [0.0, 0.0, 1.9]
    R_ref = action_space.reference_rotation(p[0])
    _, err, turn = follow_poses(action_space.arm(), q, action[:, :3], np.array([R_ref, pin.exp3(action[1, 3:6]) @ R_ref]))
    assert np.all(err <= action_space.REACH_TOL) and turn[0] < 1e-4 and turn[1] > action_space.TURN_TOL
    _, reached = action_space.decode(action, q, np.zeros(2))
    assert reached.tolist() == [True, False]


def test_the_anchor_is_the_grasp_else_the_placement_else_the_tcp():
    g, s, t = np.array([0.5, 0.1, 0.02]), np.array([0.3, -0.3, 0.1]), np.array([0.4, 0.0, 0.5])
    assert np.array_equal(action_space.anchor_point(g, s, t), g[:2])
    assert np.array_equal(action_space.anchor_point(None, s, t), s[:2])
    assert np.array_equal(action_space.anchor_point(None, None, t), t[:2])


def test_follow_poses_does_not_clamp_a_pose_past_the_joint_range(panda):
    """Poses that joint 7 reaches only past its stop give joint targets past it (the caller's
    range check sees them), not targets held at the stop."""
    from planners.ik import follow_poses
    from robots.limits import FRANKA_LIMITS

    q = HOME_Q.copy()
    q[6] = FRANKA_LIMITS.q_max[6] - 0.1
    path = q + np.outer(np.linspace(0.02, 0.2, 10), np.eye(7)[6])  # turning the wrist on, past its stop
    poses = [panda.fk(x) for x in path]
    out, err, turn = follow_poses(panda, q, np.array([T.translation for T in poses]),
                                  np.array([T.rotation for T in poses]))
    assert np.all(err < 1e-4) and np.all(turn < 1e-4) and out[-1, 6] > FRANKA_LIMITS.q_max[6]
    with pytest.raises(ValueError, match="positions"):
        follow_poses(panda, q, np.zeros((2, 3)), np.zeros((3, 3, 3)))


def test_head_samples_in_the_tcp_space_hold_the_experts_poses_about_the_chains_anchor(data):
    """Every step's chunk, unnormalized and decoded about the anchor of that step's chain, gives
    back the expert's TCP targets; the anchor of a step whose chain holds a grasp is that grasp."""
    from coa_hybrid.data.store import demo_names, open_dataset
    from coa_hybrid.data.windows import DemoWindows, HeadSamples, Normalizer
    from coa_hybrid.policy.features import LIFT_SCALE

    base = DemoWindows(data).normalizer
    joints = HeadSamples(data, base, quiet=True)
    hs = HeadSamples(data, base, quiet=True, action_space="tcp")
    a = hs.arrays
    assert hs.normalizer.space == "tcp" and joints.normalizer.space == "joints"
    assert a["actions"].shape == (len(hs), 8, 7) and a["actions"].min() >= -1 - 1e-6 and a["actions"].max() <= 1 + 1e-6
    np.testing.assert_array_equal(a["head_state"], joints.arrays["head_state"])  # the same condition
    with open_dataset(data) as f:
        g = f["data"][demo_names(f)[0]]
        acts, proprio = g["actions"][()], g["obs"]["proprio"][()]
    raw = hs.normalizer.unnormalize_actions(a["actions"][: len(acts)])
    grasp_steps = np.flatnonzero(a["select_mask"][: len(acts), 1])
    assert len(grasp_steps) > 10
    for t in grasp_steps[:: max(1, len(grasp_steps) // 8)]:
        tcp = a["head_state"][t, 9:12]
        anchor = (a["head_state"][t, 18:21] / LIFT_SCALE + tcp)[:2]  # the lifted grasp, as the head reads it
        chunk = acts[np.minimum(np.arange(t, t + 8), len(acts) - 1)]
        targets, reached = action_space.decode(raw[t], proprio[t, :7], anchor)
        assert reached.all()
        np.testing.assert_allclose(action_space.tcp_poses(targets)[0], action_space.tcp_poses(chunk)[0], atol=2e-3)
        turns = [pin.log3(a @ b.T) for a, b in zip(action_space.tcp_poses(targets)[1], action_space.tcp_poses(chunk)[1])]
        assert np.abs(turns).max() < 1e-2  # and the expert's orientations, about the natural one
    # the statistics say what the actions are; joint-space helpers refuse them
    stats = hs.normalizer.to_json()
    assert stats["actions"] == "anchored_tcp_natural_yaw"
    with pytest.raises(ValueError, match="tcp"):
        hs.normalizer.to_absolute(a["actions"][0], proprio[0, :7])
    with pytest.raises(ValueError, match="'anchored_tcp', not one of"):  # the first version's turn frame
        Normalizer.from_json({**stats, "actions": "anchored_tcp"})
    with pytest.raises(ValueError, match="action space"):
        HeadSamples(data, base, quiet=True, action_space="cartesian")


def test_the_head_stage_trains_a_tcp_head_that_the_learned_mode_runs(data, ck, tmp_path, capsys, monkeypatch):
    from coa_hybrid.training.config import HeadOptions, TrainConfig
    from coa_hybrid.errors import ConfigError
    from models.checkpoint import load_checkpoint

    kw = ["--data", str(data), "--steps", "2", "--batch-size", "4", "--quiet"]
    tcp = tmp_path / "tcp"
    assert main(["train", "--stage", "head", "--variant", "text", "--action-space", "tcp", "--init-from", str(ck),
                 "--out", str(tcp), *kw]) == 0
    policy, state, _ = load_checkpoint(tcp)
    assert policy.cfg.action_space == "tcp" and policy.cfg.action_dim == 7 and not state["head_warm_start"]
    assert state["normalizer"]["actions"] == "anchored_tcp_natural_yaw" and len(state["normalizer"]["action_min"]) == 7
    # a fine-tune keeps the init's action space and head; asking for joints trains a new head
    assert main(["train", "--stage", "head", "--variant", "text", "--init-from", str(tcp),
                 "--out", str(tmp_path / "warm"), *kw]) == 0
    warm, warm_state, _ = load_checkpoint(tmp_path / "warm")
    assert warm.cfg.action_space == "tcp" and warm_state["head_warm_start"]
    assert warm_state["normalizer"] == state["normalizer"]
    assert main(["train", "--stage", "head", "--variant", "text", "--action-space", "joints", "--init-from", str(tcp),
                 "--out", str(tmp_path / "joints"), *kw]) == 0
    joints, joints_state, _ = load_checkpoint(tmp_path / "joints")
    assert joints.cfg.action_dim == 8 and not joints_state["head_warm_start"]
    capsys.readouterr()
    assert main(["train", "--action-space", "tcp", "--data", str(data), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "--stage head" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="joints, tcp"):
        TrainConfig(data=data, out=tmp_path / "c", stage="head", init_from=ck, head=HeadOptions(action_space="cartesian"))
    # the learned mode decodes its chunks about the chain's anchor: a chunk that holds the TCP where
    # it is gives back the joints it started from, and one that moves it 1 cm along x moves it so
    import coa_hybrid.agents.learned as agent
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.policy.decoding import Decoding
    from coa_hybrid.sim.cell import Cell
    from coa_hybrid.sim.env import EnvConfig, Environment
    from coa_hybrid.report import SafetyReport
    from coa_hybrid.tasks import make_task

    anchors = []
    real_anchor = agent.chain_anchor
    monkeypatch.setattr(agent, "chain_anchor", lambda *a: anchors.append(real_anchor(*a)) or anchors[-1])
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(4)
    lp = load_policy(tcp)
    predict = lp.policy.predict
    for move in (0.0, 0.01):
        def planned(batch, **kw):
            _, chain = predict(batch, **kw)  # the real chain and anchor, then a chunk we know
            q = env.proprio()[:7].astype(float)
            p, R = action_space.tcp_poses(q)
            chunk = np.zeros((8, 7))
            chunk[:, :3] = p[0] + np.outer(np.arange(1, 9), [move, 0.0, 0.0])
            chunk[:, :2] -= anchors[-1]
            chunk[:, 3:6] = pin.log3(R[0] @ action_space.reference_rotation(p[0]).T)  # the wrist as it is
            chunk[:, 6] = 0.08
            return agent.torch.from_numpy(lp.normalizer.normalize_actions(chunk))[None], chain

        monkeypatch.setattr(lp.policy, "predict", planned)
        bot = agent.PolicyAgent(Cell(env, env.success), SafetyReport(run={}), lp, decoding=Decoding(),
                                instruction=env.instruction, label="trash", time_limit=90.0)
        q0 = env.proprio()[:7].astype(float)
        acts, _, _ = bot.decide()
        p0 = action_space.tcp_poses(q0)[0][0]
        np.testing.assert_allclose(action_space.tcp_poses(acts)[0] - p0,
                                   np.outer(np.arange(1, 5), [move, 0, 0]), atol=2e-4)
        np.testing.assert_allclose(q0, action_space.REST, atol=1e-9)  # the episode starts at the rest posture
        if not move:  # a chunk holding the TCP leaves the joints as they are (no error, no null-space pull)
            np.testing.assert_allclose(acts[:, :7], np.repeat(q0[None], len(acts), 0), atol=1e-3)
    # and an episode runs with it as `run` decodes it, in range
    run = tmp_path / "run"
    monkeypatch.undo()
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(tcp),
                 "--seed", "4", "--time-limit", "0.6", "--samples", "2", "--in-range", "--out", str(run),
                 "--quiet"]) == 0
    rep = json.loads((run / "episode_0000.json").read_text())
    assert rep["affordances"] and rep["run"]["decoding"]["in_range"]


def test_the_config_names_the_action_space_and_its_size():
    from models.config import PolicyConfig

    cfg = PolicyConfig(head_condition="chain", action_space="tcp", action_dim=7)
    assert PolicyConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="action_dim"):
        PolicyConfig(head_condition="chain", action_space="tcp")
    with pytest.raises(ValueError, match="head_condition 'chain'"):
        PolicyConfig(action_space="tcp", action_dim=7)
    with pytest.raises(ValueError, match="action_space must be one of"):
        PolicyConfig(action_space="cartesian")


def test_the_rest_posture_keeps_the_replayed_elbow_near_the_experts(data):
    """The fixture's demos replayed through encode and decode (`action_space.replay`: 4 actions a
    decision, each decision from where the last left the arm). On the demos that keep the expert's
    home branch (`on_home_branch`: the branch its IK seeds first), the IK's pull towards
    `action_space.REST` keeps the elbow and forearm nearer the expert's than a pull towards the
    demos' mean joints (the rest posture used before); the TCP is reached either way. (Where the
    expert swung the elbow over, the base turned 2-2.6 rad, neither pull follows it.)"""
    from coa_hybrid.data.store import demo_names, open_dataset

    arm = action_space.arm()

    def elbow(q):
        return np.array([arm.fk(q[:7], n).translation for n in ("panda_link4", "panda_link5", "panda_link6")])

    with open_dataset(data) as f:
        demos = [(f["data"][n]["actions"][()], f["data"][n]["obs"]["proprio"][()]) for n in demo_names(f)]
    mean = np.concatenate([p[:, :7] for _, p in demos]).mean(0)
    home_branch = [(a, p) for a, p in demos if action_space.on_home_branch(p)]
    assert home_branch
    dev = {}
    for label, rest in (("rest", action_space.REST), ("mean", mean)):
        steps = []
        for acts, proprio in home_branch:
            out, reached = action_space.replay(acts, proprio[0], rest)
            assert out.shape == acts.shape and reached.all()
            np.testing.assert_allclose(action_space.tcp_poses(out)[0], action_space.tcp_poses(acts)[0], atol=2e-3)
            steps += [np.linalg.norm(elbow(a) - elbow(b), axis=1).max() for a, b in zip(out, acts)]
        dev[label] = float(np.median(steps))
    assert dev["rest"] < 0.5 * dev["mean"], dev


def test_the_home_branch_is_the_base_within_a_radian_of_home():
    path = np.tile(HOME_Q, (5, 1))
    assert action_space.on_home_branch(path)
    path[3, 0] = HOME_Q[0] + action_space.HOME_BRANCH_BASE + 0.01  # one step swung over is enough
    assert not action_space.on_home_branch(path)
    path[3, 0] = HOME_Q[0] - action_space.HOME_BRANCH_BASE + 0.01
    assert action_space.on_home_branch(path)
