"""Regenerate the README figures: `python docs/make_figures.py` (writes docs/images/*.png)."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import FIGURE_SAMPLES, Environment
from coa_hybrid.agents.planner.expert import PlannerExpert
from coa_hybrid.report import SafetyReport
from coa_hybrid.tasks import make_task
from coa_hybrid.evaluation.video import RolloutRecorder

OUT = Path(__file__).resolve().parent / "images"


def main(seed: int = 2) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(seed)
    rec = RolloutRecorder(env, width=480, height=360, fps=10, label=f"CleanTrash planner seed {seed}")
    expert = PlannerExpert(env, SafetyReport(run={}))
    expert.actuator.on_step = lambda: rec.capture(expert.preview_tcp, expert.preview_points)
    expert.run()
    frames = rec.frames
    picks = [frames[int(f * (len(frames) - 1))] for f in (0.08, 0.2, 0.33, 0.45)]
    grid = np.vstack([np.hstack(picks[:2]), np.hstack(picks[2:])])
    imageio.imwrite(OUT / "rollout.png", grid)
    env.reset(seed)
    views = [env.render(c, width=320, height=240, shadows=True, samples=FIGURE_SAMPLES).rgb
             for c in ("front", "side", "wrist", "overview")]
    imageio.imwrite(OUT / "cameras.png", np.hstack(views))
    env.close()
    affordance_figure(seed)
    tasks_figure(seed)
    print(f"wrote {OUT / 'rollout.png'}, {OUT / 'cameras.png'}, {OUT / 'affordances.png'} and {OUT / 'tasks.png'}")
    if (BUNDLED_CHECKPOINT / "model.safetensors").exists():
        verified_figure(seed)
        learned_figure((1000, 1001, 1002, 1003))
        perceived_figure(seed)
        print(f"wrote {OUT / 'verified.png'}, {OUT / 'learned.png'} and {OUT / 'perceived.png'}")


def learned_figure(seeds: tuple[int, ...]) -> None:
    """The bundled policy's first predicted chain on layouts no demonstration was recorded on,
    drawn on its front camera (learned mode: as predicted)."""
    from coa_hybrid.agents.learned import PolicyAgent
    from coa_hybrid.policy.loading import load_policy

    lp = load_policy(BUNDLED_CHECKPOINT)
    env = Environment(make_task("CleanTrash", obstacles=True))
    shots = []
    for seed in seeds:
        env.reset(seed)
        agent = PolicyAgent(Cell(env, env.success), SafetyReport(run={}), lp, instruction=env.instruction, label="trash",
                            time_limit=0.1)
        rec = RolloutRecorder(env, camera="front", width=384, height=384, fps=5, label=f"seed {seed}")
        agent.actuator.on_step = lambda: rec.on_step(agent)
        agent.run()
        shots.append(rec.frames[0])
    env.close()
    imageio.imwrite(OUT / "learned.png", np.vstack([np.hstack(shots[:2]), np.hstack(shots[2:])]))


def verified_figure(seed: int, decisions: tuple[int, ...] = (1, 3)) -> None:
    """Learned (left, thin, second palette) and verified (right) chains of the bundled policy at
    two decisions of a verified rollout, on the policy's front camera."""
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.agents.verified import VerifiedAgent
    from robots.pinocchio_panda import load_pinocchio_panda

    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(seed)
    lp = load_policy(BUNDLED_CHECKPOINT)
    agent = VerifiedAgent(env, SafetyReport(run={}), lp, panda=load_pinocchio_panda(), instruction=env.instruction,
                          time_limit=0.4 * (max(decisions) + 1))
    rec = RolloutRecorder(env, camera="front", width=384, height=384, fps=5, label=f"seed {seed}")
    shots: dict[int, np.ndarray] = {}

    def on_step() -> None:
        n = len(rec.frames)
        rec.on_step(agent)
        if len(rec.frames) > n and agent.log.decisions in decisions and agent.log.decisions not in shots:
            shots[agent.log.decisions] = rec.frames[-1]

    agent.actuator.on_step = on_step
    agent.run()
    env.close()
    imageio.imwrite(OUT / "verified.png", np.vstack([shots[d] for d in decisions if d in shots]))


class _Snapshot(Exception):
    """Ends a figure's rollout once its picture is taken."""


def perceived_figure(seed: int, decision: int = 8, size: tuple[int, int] = (1280, 960)) -> None:
    """The true scene (left) and what the perceived verified agent knows of it at one decision
    (right, the same camera): the fused voxels of its OcTree coloured by height, the segment's
    target in orange; the robot is not in the map (its own points are filtered out). Taken at
    the first decision from `decision` on with a target."""
    import cv2

    from coa_hybrid.agents.perceived import PerceivedAgent
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.sim.cell import object_word
    from robots.pinocchio_panda import load_pinocchio_panda

    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(seed)
    agent = PerceivedAgent(Cell(env, env.success), SafetyReport(run={}), load_policy(BUNDLED_CHECKPOINT),
                           panda=load_pinocchio_panda(), instruction=env.instruction, label=object_word(env),
                           time_limit=60.0)
    shot: dict[str, np.ndarray] = {}

    def on_step() -> None:
        if agent.log.decisions >= decision and agent.world.target is not None and not shot:
            world = agent.world
            shot["scene"] = world.scene.occupied.copy()
            box = None if world.target is None else world.target.box(floor=agent.cell.workspace.table_z)
            shot["target"] = (np.zeros(len(shot["scene"]), bool) if box is None else
                              np.all((shot["scene"] >= box[0]) & (shot["scene"] <= box[1]), axis=1))
            frame = env.render("overview", width=size[0], height=size[1], shadows=True, samples=FIGURE_SAMPLES)
            shot["rgb"], shot["camera"], shot["decision"] = frame.rgb, frame.camera, agent.log.decisions
            raise _Snapshot

    agent.actuator.on_step = on_step
    try:
        agent.run()
    except _Snapshot:
        pass
    env.close()
    pts, target, camera = shot["scene"], shot["target"], shot["camera"]
    uv, z = camera.project(pts)
    h, w = size[1], size[0]
    canvas = np.full((h, w, 3), 30, np.uint8)
    table = agent.cell.workspace.table  # the calibrated table top, for context
    cx, cy, hx, hy = table.T_world_shape[0, 3], table.T_world_shape[1, 3], table.size[0], table.size[1]
    corners = np.array([[cx - hx, cy - hy], [cx + hx, cy - hy], [cx + hx, cy + hy], [cx - hx, cy + hy]])
    quad, _ = camera.project(np.column_stack([corners, np.full(4, agent.cell.workspace.table_z)]))
    cv2.fillPoly(canvas, [np.round(quad).astype(np.int32)], (70, 70, 70))
    f = camera.K[0, 0]
    heights = np.clip((pts[:, 2] - agent.cell.workspace.table_z) / 0.25, 0, 1)
    colours = cv2.applyColorMap((40 + 215 * heights).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
    for i in np.argsort(-z):  # far voxels first
        if z[i] <= 0:
            continue
        r = max(1, int(round(0.5 * 0.01 * f / z[i])))
        c = (0, 140, 255) if target[i] else tuple(int(v) for v in colours[i])
        u, v = int(round(uv[i, 0])), int(round(uv[i, 1]))
        cv2.rectangle(canvas, (u - r, v - r), (u + r, v + r), c, -1)
        if r >= 3:
            cv2.rectangle(canvas, (u - r, v - r), (u + r, v + r), (20, 20, 20), 1)
    canvas = cv2.cvtColor(canvas, cv2.COLOR_BGR2RGB)
    # crop both to the voxels (with a margin), then scale to the figure's width
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    (u0, v0), (u1, v1) = uv[inside].min(axis=0), uv[inside].max(axis=0)
    m = 0.15 * max(u1 - u0, v1 - v0)
    u0, v0 = int(max(0, u0 - m)), int(max(0, v0 - 2 * m))
    u1, v1 = int(min(w, u1 + m)), int(min(h, v1 + m))
    panels = []
    for img, text in ((shot["rgb"], "the true scene"), (canvas, f"perceived OcTree, decision {shot['decision']}")):
        crop = cv2.resize(np.ascontiguousarray(img[v0:v1, u0:u1]), (480, int(480 * (v1 - v0) / (u1 - u0))),
                          interpolation=cv2.INTER_AREA)
        cv2.putText(crop, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        panels.append(crop)
    imageio.imwrite(OUT / "perceived.png", np.hstack(panels))


def affordance_figure(seed: int) -> None:
    """One frame per affordance type (and the whole chain) from a labelled live rollout."""
    from coa_hybrid.affordances.text import parse
    from coa_hybrid.affordances.overlay import caption, draw_chain
    from coa_hybrid.data.show import record_live
    import cv2

    rgb, texts, camera = record_live("CleanTrash", True, seed)
    picks = {"object": 0, "grasp": 0, "spatial": 0, "movement": 0, "chain": 0}
    holding = next(i for i, t in enumerate(texts) if not t.startswith("object"))
    picks["movement"] = picks["spatial"] = holding + 5
    panels = []
    for kind, i in picks.items():
        big = cv2.resize(rgb[i], (384, 384), interpolation=cv2.INTER_NEAREST)
        chain = parse(texts[i], camera=camera).chain.scaled(3)
        draw_chain(big, chain, kinds=("object", "grasp", "spatial", "movement") if kind == "chain" else (kind,))
        caption(big, kind if kind != "chain" else "the chain at step 0")
        panels.append(big)
    imageio.imwrite(OUT / "affordances.png", np.hstack(panels))


def tasks_figure(seed: int) -> None:
    """Every task (a row) in every scene variant (a column), the front camera at reset."""
    from coa_hybrid.affordances.overlay import caption
    from coa_hybrid.sim.variants import VARIANTS
    from coa_hybrid.tasks import TASKS

    rows = []
    for name in sorted(TASKS):
        row = []
        for variant in VARIANTS:
            env = Environment(make_task(name, obstacles=True, variant=variant))
            env.reset(seed)
            row.append(caption(env.render("front", width=320, height=240).rgb.copy(), f"{name}, {variant}"))
            env.close()
        rows.append(np.hstack(row))
    imageio.imwrite(OUT / "tasks.png", np.vstack(rows))


if __name__ == "__main__":
    main()
