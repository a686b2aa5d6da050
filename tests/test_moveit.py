"""MoveIt scenes and requests in (planners.moveit) and `coa-hybrid plan`: each primitive type, both
pose spellings, an ACM entry, the entries the project does not support, and one problem planned
through the command line."""

import dataclasses
import json

import numpy as np
import pytest

from coa_hybrid.cli import main
from planners.collision import CollisionQuery
from planners.moveit import SceneError, load_request, load_scene, plan_problem, problem_world
from planners.ompl_planner import COMPILED
from robots.limits import FRANKA_LIMITS

SCENE = """
robot_state:
  joint_state:
    name: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7,
           panda_finger_joint1, panda_finger_joint2]
    position: [0, -0.785, 0, -2.356, 0, 1.571, 0.785, 0.03, 0.03]
allowed_collision_matrix:
  entry_names: [panda_leftfinger, panda_link5, panda_rightfinger, wall]
  entry_values:
    - [false, false, false, true]
    - [false, false, false, false]
    - [false, false, false, true]
    - [true, false, true, false]
world:
  collision_objects:
    - id: wall
      primitives: [{type: box, dimensions: [0.3, 0.12, 0.4]}]
      primitive_poses: [{position: [0.45, 0.0, 0.3], orientation: [0, 0, 0, 1]}]
    - id: ball
      header: {frame_id: world}
      pose: {position: {x: 0.1, y: 0.0, z: 0.0}, orientation: {x: 0, y: 0, z: 0, w: 1}}
      primitives: [{type: 2, dimensions: [0.05]}]
      primitive_poses: [{position: {x: -0.5, y: 0.4, z: 0.5}, orientation: {x: 0, y: 0, z: 0, w: 1}}]
    - id: can
      primitives: [{type: cylinder, dimensions: [0.2, 0.04]}]
      primitive_poses: [{position: [0.3, -0.45, 0.1], orientation: [0, 0.7071068, 0, 0.7071068]}]
"""

REQUEST = """
group_name: panda_arm
start_state:
  joint_state:
    name: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7,
           panda_finger_joint1, panda_finger_joint2]
    position: [{start}, 0.04, 0.04]
goal_constraints:
  - joint_constraints:
{goal}
"""


def _request(tmp_path, start, goal, name="request.yaml"):
    joints = "\n".join(f"      - {{joint_name: panda_joint{i + 1}, position: {g}}}" for i, g in enumerate(goal))
    path = tmp_path / name
    path.write_text(REQUEST.format(start=", ".join(map(str, start)), goal=joints))
    return path


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "scene.yaml"
    path.write_text(SCENE)
    return path


def test_a_scene_reads_each_primitive_its_pose_and_the_acm(scene_file):
    scene = load_scene(scene_file)
    by = {s.name: s for s in scene.shapes}
    assert by["wall"].kind == "box" and by["wall"].size == pytest.approx((0.15, 0.06, 0.2))
    np.testing.assert_allclose(by["wall"].T_world_shape[:3, 3], [0.45, 0.0, 0.3])
    assert by["ball"].kind == "sphere" and by["ball"].size == (0.05,)
    np.testing.assert_allclose(by["ball"].T_world_shape[:3, 3], [-0.4, 0.4, 0.5])  # object pose then primitive pose
    can = by["can"]
    assert can.kind == "cylinder" and can.size == pytest.approx((0.04, 0.1))  # MoveIt: [height, radius]
    np.testing.assert_allclose(can.T_world_shape[:3, 2], [1.0, 0.0, 0.0], atol=1e-6)  # turned 90 deg about y
    assert scene.allowed == frozenset({("panda_leftfinger", "wall"), ("panda_rightfinger", "wall")})
    assert scene.q[3] == pytest.approx(-2.356) and scene.fingers == pytest.approx(0.03)


def test_an_acm_entry_leaves_its_pair_unchecked(scene_file, pose_q):
    scene = load_scene(scene_file)
    world, query = problem_world(scene, 0.04)
    fingers = {("panda_leftfinger", "wall"), ("panda_rightfinger", "wall")}
    for z in (0.49, 0.44):  # the finger tips in the wall's top (0.5 m), then the hand too
        q = pose_q([0.45, 0.0, z])
        hit = set(world.check(q, CollisionQuery(margin=0.0)).pairs)
        assert fingers <= hit
        assert not fingers & set(world.check(q, query).pairs)
        assert world.is_valid(q, query) == (hit <= fingers)
        assert world.first_invalid(np.stack([q] * 12), query) == (-1 if hit <= fingers else 0)
    assert world.is_valid(pose_q([0.45, 0.0, 0.49]), query) and not world.is_valid(q, query)


@pytest.mark.parametrize("edit, message", [
    (("primitives: [{type: box, dimensions: [0.3, 0.12, 0.4]}]", "primitives: [{type: cone, dimensions: [0.3, 0.1]}]"),
     "primitive type 'cone' is not supported; supported: box, sphere and cylinder primitives"),
    (("    - id: ball\n", "    - id: ball\n      meshes: [{vertices: []}]\n"),
     "meshes are not supported; supported: box, sphere and cylinder primitives"),
    (("      header: {frame_id: world}", "      header: {frame_id: camera}"),
     "frame 'camera' is not supported; supported: the planning frame"),
    (("dimensions: [0.05]", "dimensions: [-0.05]"), "a sphere needs 1 positive dimensions"),
    (("world:\n", "world:\n  octomap: {octomap: {id: OcTree}}\n"), "world.octomap is not supported"),
])
def test_what_the_project_does_not_read_is_refused_by_name(scene_file, edit, message):
    scene_file.write_text(SCENE.replace(*edit))
    with pytest.raises(SceneError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_scene(scene_file)


def test_a_request_needs_a_joint_goal(tmp_path):
    start, goal = [0, -0.785, 0, -2.356, 0, 1.571, 0.785], [0.5, -0.5, 0, -2.0, 0, 1.6, 0.8]
    req = load_request(_request(tmp_path, start, goal))
    np.testing.assert_allclose(req.start, start)
    np.testing.assert_allclose(req.goal, goal)
    assert req.fingers == 0.04 and req.group == "panda_arm"
    path = _request(tmp_path, start, goal[:6], "short.yaml")
    with pytest.raises(SceneError, match="goal joint_constraints lack panda_joint7"):
        load_request(path)
    path.write_text(path.read_text().replace("  - joint_constraints:", "  - position_constraints: [{link_name: x}]\n"
                                                                        "    joint_constraints:"))
    with pytest.raises(SceneError, match="position_constraints goals are not supported; supported: joint_constraints"):
        load_request(path)


def test_a_problem_around_a_wall_is_planned_checked_and_written(scene_file, tmp_path, pose_q, capsys):
    a = pose_q([0.40, -0.32, 0.25])
    b = pose_q([0.40, 0.32, 0.25], a)
    request = _request(tmp_path, a.round(6), b.round(6))
    scene, req = load_scene(scene_file), load_request(request)
    world, query = problem_world(scene, req.fingers)
    res = plan_problem(world, query, req, seed=1)
    assert res.ok and len(res.path) > 2 and res.recheck.ok and res.limits.ok  # around the wall, not through
    assert world.first_invalid(res.trajectory.q, query) == -1  # (the ACM lets the fingers touch the wall)
    out = tmp_path / "out"
    assert main(["plan", "--scene", str(scene_file), "--request", str(request), "--out", str(out), "--seed", "1"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [c["id"] for c in report["checks"]] == ["start", "goal", "plan", "collision[trajectory]",
                                                  "limits[trajectory]"]
    assert all(c["status"] == "pass" for c in report["checks"]) and report["outcome"]["success"]
    traj = json.loads((out / "trajectory.json").read_text())
    np.testing.assert_allclose(traj["positions"][0], a.round(6), atol=1e-9)
    np.testing.assert_allclose(traj["positions"][-1], b.round(6), atol=1e-9)
    first = (out / "report.json").read_bytes()
    assert main(["plan", "--scene", str(scene_file), "--request", str(request), "--out", str(out), "--seed", "1",
                 "--video"]) == 0
    assert (out / "report.json").read_bytes() == first  # the same seed, the same report
    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(str(out / "trajectory.mp4"))]
    duration = (len(traj["positions"]) - 1) * traj["dt_s"]
    assert len(frames) == pytest.approx(duration * 25, abs=2) and frames[0].std() > 10  # 25 fps, not blank
    inside = _request(tmp_path, a.round(6), pose_q([0.45, 0.0, 0.40]).round(6), "inside.yaml")  # a goal in the wall
    assert main(["plan", "--scene", str(scene_file), "--request", str(inside), "--out", str(tmp_path / "in")]) == 0
    report = json.loads((tmp_path / "in" / "report.json").read_text())
    assert [(c["id"], c["code"]) for c in report["checks"]] == [("start", "OK"), ("goal", "E_GOAL_IN_COLLISION")]
    assert "panda_hand" in report["checks"][1]["message"] and not report["outcome"]["success"]
    assert not (tmp_path / "in" / "trajectory.json").exists()
    capsys.readouterr()
    assert main(["plan", "--scene", str(tmp_path / "none.yaml"), "--request", str(request)]) == 2
    assert "none.yaml: cannot be read" in capsys.readouterr().err


def test_a_trajectory_the_recheck_refuses_is_planned_again_at_its_resolution(scene_file, tmp_path, pose_q,
                                                                             monkeypatch):
    """The planner checks its motions every 0.01 rad; where the timed trajectory fails the 0.005 rad
    re-check, the problem is planned once more with motions checked at 0.005 rad, then with the
    next seed too."""
    import planners.moveit as moveit
    import planners.timing as timing

    a = pose_q([0.40, -0.32, 0.25])
    b = pose_q([0.40, 0.32, 0.25], a)
    scene, req = load_scene(scene_file), load_request(_request(tmp_path, a.round(6), b.round(6)))
    world, query = problem_world(scene, req.fingers)
    through = timing.jerk_limited_segment(req.start, req.goal, dt=0.02, limits=timing.TimingConfig().limits())
    calls = []
    original = timing.on_the_path

    def first_through_the_wall(*args, **kw):
        calls.append(1)
        return (through, None) if len(calls) == 1 else original(*args, **kw)  # as the unchecked segments come

    monkeypatch.setattr(moveit, "on_the_path", first_through_the_wall)
    res = plan_problem(world, query, req, seed=1)
    assert len(calls) == 2 and res.ok and res.how.endswith("at 0.005 rad")
    assert world.first_invalid(through.q, query) >= 0  # what was refused did go through the wall
    seeds, planned = [], moveit.plan_in_world

    def twice_through_the_wall(*args, **kw):
        calls.append(1)
        return (through, None) if len(calls) <= 4 else original(*args, **kw)

    def seeded(*args, **kw):
        seeds.append(kw["seed"])
        return planned(*args, **kw)

    monkeypatch.setattr(moveit, "on_the_path", twice_through_the_wall)
    monkeypatch.setattr(moveit, "plan_in_world", seeded)
    res = plan_problem(world, query, req, seed=1)  # refused at 0.01 and at 0.005 rad: the next seed
    assert seeds == [1, 1, 2] and res.ok and res.recheck.ok
    calls.clear()
    monkeypatch.setattr(moveit, "on_the_path", lambda *args, **kw: (through, None))
    res = plan_problem(world, query, req, seed=1)  # refused every time: not ok, and the report says why
    assert not res.ok and not res.recheck.ok and res.status == "exact"


def test_a_spline_past_a_joints_stop_gives_way_to_the_straight_segments(scene_file, tmp_path, pose_q, monkeypatch):
    """The path may touch a stop (MoveIt's goals lie at them); TOPP-RA's spline can overshoot it
    (or TOPP-RA finds none): then the trajectory is the exact straight segments of the checked
    path, within the limits."""
    import planners.moveit as moveit

    a = pose_q([0.40, -0.32, 0.25])
    b = pose_q([0.40, 0.32, 0.25], a)
    scene, req = load_scene(scene_file), load_request(_request(tmp_path, a.round(6), b.round(6)))
    world, query = problem_world(scene, req.fingers)
    original = moveit.parameterize_path

    def past_the_stop(path, **kw):
        spline = original(path, **kw)
        q = spline.q.copy()
        q[len(q) // 2, 0] = FRANKA_LIMITS.q_max[0] + 1e-3
        return dataclasses.replace(spline, q=q)

    monkeypatch.setattr(moveit, "parameterize_path", past_the_stop)
    res = plan_problem(world, query, req, seed=1)
    assert res.ok and res.limits.ok and res.trajectory.method == "ruckig"
    monkeypatch.setattr(moveit, "parameterize_path", lambda path, **kw: None)  # TOPP-RA finds no timing
    res = plan_problem(world, query, req, seed=1)
    assert res.ok and res.limits.ok and res.recheck.ok and res.trajectory.method == "ruckig"


def test_the_planner_is_a_choice_and_in_the_report(scene_file, tmp_path, pose_q):
    a = pose_q([0.40, -0.32, 0.25])
    b = pose_q([0.40, 0.32, 0.25], a)
    request = _request(tmp_path, a.round(6), b.round(6))
    for planner in (COMPILED, "RRTConnect"):
        out = tmp_path / planner
        assert main(["plan", "--scene", str(scene_file), "--request", str(request), "--out", str(out),
                     "--planner", planner]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["run"]["planner"] == planner and report["outcome"]["success"]
        assert report["checks"][2]["message"].startswith(planner)


def test_the_link_meshes_are_the_default_model_and_the_capsules_a_choice(scene_file, tmp_path, pose_q, capsys):
    """MoveIt (and MotionBenchMaker, and the simulator) use the Panda's link meshes; the project's
    capsules are coarser: a hand 2-4 cm from the wall is free in the meshes and touches in the capsules."""
    a = pose_q([0.40, -0.32, 0.25])
    near = pose_q([0.27, 0.0, 0.45])
    request = _request(tmp_path, a.round(6), near.round(6))
    scene, req = load_scene(scene_file), load_request(request)
    meshes, query = problem_world(scene, req.fingers)
    capsules, _ = problem_world(scene, req.fingers, geometry="capsule")
    assert meshes.panda.geometry == "mesh" and capsules.panda.geometry == "capsule"
    assert meshes.is_valid(req.goal, query) and not capsules.is_valid(req.goal, query)
    res = plan_problem(meshes, query, req, seed=0)
    assert res.ok and meshes.first_invalid(res.trajectory.q, query) == -1
    for geometry, success in (("mesh", True), ("capsule", False)):
        out = tmp_path / geometry
        assert main(["plan", "--scene", str(scene_file), "--request", str(request), "--out", str(out),
                     "--geometry", geometry]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["outcome"]["success"] == success and report["run"]["geometry"] == geometry
    assert report["checks"][1]["code"] == "E_GOAL_IN_COLLISION" and "panda_hand" in report["checks"][1]["message"]
    capsys.readouterr()
    assert main(["plan", "--scene", str(scene_file), "--request", str(request), "--geometry", "spheres"]) == 2
    err = capsys.readouterr().err
    assert "spheres" in err and "mesh" in err and "capsule" in err and "Traceback" not in err


def test_bench_mbm_runs_a_family_lists_the_invalid_and_plots(scene_file, tmp_path, pose_q):
    """benchmarks/bench_mbm.py on a folder of two problems (around the wall; a goal inside it): one
    solved, one listed as invalid (not planned), the summary line and the plot of the times."""
    import subprocess
    import sys
    from pathlib import Path

    family = tmp_path / "wall_family"
    family.mkdir()
    a, b = pose_q([0.40, -0.32, 0.25]), pose_q([0.40, 0.32, 0.25])
    for n, goal in ((1, b), (2, pose_q([0.45, 0.0, 0.40]))):
        (family / f"scene{n:04d}.yaml").write_text(SCENE)
        _request(family, a.round(6), goal.round(6), f"request{n:04d}.yaml")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_mbm.py"), str(family), "--without-mplib",
                          "--plot", str(tmp_path / "times.png")], capture_output=True, text=True, timeout=300,
                         cwd=root)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    summary = next(line for line in lines if line.startswith("mbm:"))
    assert summary.startswith("mbm: solved 1/1 valid of 2,") and "0 solutions the exact re-check rejects" in summary
    assert any("invalid in the project's model (1): scene0002 (goal:" in line for line in lines)
    png = (tmp_path / "times.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
