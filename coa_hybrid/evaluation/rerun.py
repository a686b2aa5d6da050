"""Rerun recordings (.rrd) of rollouts and of dataset demos (`run --rerun`, `show --rerun`).

Entity tree, on the timelines `sim_time` (simulated seconds) and `step` (control steps, or a
demo's recorded steps):

    world/bodies/<body>                 Transform3D each logged step; its geoms below it, static
                                        (boxes, spheres, cylinders, capsules, meshes from the MuJoCo model)
    world/cameras/<camera>              the camera's pose; .../image: Pinhole, Image (and DepthImage
                                        as .../depth), the chains drawn on it in 2D: .../image/<chain>/<kind>
    world/chain/<chain>/<kind>          the chain's points lifted to 3D (where the agent lifted them)
    world/tcp/executed                  the TCP's path so far; world/tcp/planned: the planner's next movement
    world/perceived                     the perceived world's occupied voxels (perceived verified mode)
    safety/filter, safety/verdicts      the runtime filter's decision and the verifier's verdicts, a
                                        text log on the timeline; safety/checks: the report's checks at the end

<chain> is `verified` (what conditioned the head / was executed) or `learned` (the policy's own).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from coa_hybrid.affordances.overlay import ALT_COLOURS, COLOURS
from coa_hybrid.constants import cameras_of
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.errors import UserInputError

APPLICATION = "coa-hybrid"
#: control steps between two logged states of a rollout (10 Hz at the 50 Hz control rate)
EVERY = 5
#: the cameras a rollout recording renders, at this many times their policy resolution
CAMERAS, SCALE = ("front", "wrist"), 2
#: depth past this [m] (what sees nothing reads the far clipping distance) is logged as 0: no point
FAR_DEPTH = 4.0
#: camera frames are stored as JPEG (an uncompressed rollout is ~50 MB)
JPEG_QUALITY = 90


def _rr():
    try:
        import rerun as rr
    except ImportError:
        raise UserInputError("Rerun recordings need the [formats] extra (pip install -e '.[formats]'): "
                             "rerun-sdk is missing") from None
    return rr


def _blueprint(cameras: tuple[str, ...], rows: tuple[str, ...] = ("safety",)):
    """The default layout: the scene in 3D beside the cameras (chains drawn in) and the safety log."""
    import rerun.blueprint as rrb

    side = [rrb.Spatial2DView(origin=f"world/cameras/{c}/image", name=c) for c in cameras]
    side += [rrb.TextLogView(origin=r, name=r) if r == "safety" else rrb.TimeSeriesView(origin=r, name=r) for r in rows]
    scene = rrb.Spatial3DView(origin="world", name="scene", eye_controls=rrb.EyeControls3D(
        position=(1.55, -1.05, 1.05), look_target=(0.45, 0.0, 0.15), eye_up=(0.0, 0.0, 1.0)))
    return rrb.Blueprint(rrb.Horizontal(scene, rrb.Vertical(*side), column_shares=[3, 2]),
                         rrb.TimePanel(timeline="sim_time"), collapse_panels=True)


def open_recording(path: Path, name: str, cameras: tuple[str, ...] = CAMERAS, rows: tuple[str, ...] = ("safety",)):
    """A recording stream saving to `path` (its folder made), its id the name, with the default layout."""
    rr = _rr()
    path = Path(path)
    if path.suffix != ".rrd":
        raise UserInputError(f"a Rerun recording is a .rrd file, got {path}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()
    except OSError as exc:
        raise UserInputError(f"cannot write {path}: {exc.strerror or exc}") from None
    rec = rr.RecordingStream(APPLICATION, recording_id=name)
    rec.save(str(path), default_blueprint=_blueprint(cameras, rows))
    return rec


def _quat_xyzw(wxyz: np.ndarray) -> list[float]:
    w, x, y, z = (float(v) for v in wxyz)
    return [x, y, z, w]


def log_model(rec, model) -> list[str]:
    """Every visible geom of a MuJoCo model, static, under world/bodies/<body>; returns the body paths."""
    import mujoco

    rr = _rr()
    T = mujoco.mjtGeom
    paths = [f"world/bodies/{model.body(b).name or f'body{b}'}" for b in range(model.nbody)]
    for g in range(model.ngeom):
        rgba = model.geom_rgba[g]
        if rgba[3] <= 0.0:
            continue
        kind, size = int(model.geom_type[g]), model.geom_size[g]
        colour = [int(255 * c) for c in rgba]
        pose = rr.Transform3D(translation=model.geom_pos[g], quaternion=_quat_xyzw(model.geom_quat[g]))
        if kind == T.mjGEOM_BOX:
            shape = rr.Boxes3D(half_sizes=[size], colors=[colour])
        elif kind == T.mjGEOM_PLANE:
            shape = rr.Boxes3D(half_sizes=[[min(size[0] or 1.0, 1.0), min(size[1] or 1.0, 1.0), 0.0005]], colors=[colour])
        elif kind in (T.mjGEOM_SPHERE, T.mjGEOM_ELLIPSOID):
            shape = rr.Ellipsoids3D(half_sizes=[size if kind == T.mjGEOM_ELLIPSOID else [size[0]] * 3],
                                    colors=[colour], fill_mode="solid")
        elif kind == T.mjGEOM_CYLINDER:
            shape = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[colour], fill_mode="solid")
        elif kind == T.mjGEOM_CAPSULE:  # Rerun's capsule runs from its origin up z
            shape = rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]],
                                  colors=[colour], fill_mode="solid")
        elif kind == T.mjGEOM_MESH:
            m = model.geom_dataid[g]
            v0, nv, f0, nf = model.mesh_vertadr[m], model.mesh_vertnum[m], model.mesh_faceadr[m], model.mesh_facenum[m]
            shape = rr.Mesh3D(vertex_positions=model.mesh_vert[v0:v0 + nv], triangle_indices=model.mesh_face[f0:f0 + nf],
                              albedo_factor=colour)
        else:
            continue
        path = f"{paths[model.geom_bodyid[g]]}/{model.geom(g).name or f'geom{g}'}"
        rec.log(path, pose, static=True)
        rec.log(path, shape, static=True)
    return paths


def log_bodies(rec, paths: list[str], data) -> None:
    rr = _rr()
    for b, path in enumerate(paths):
        if b:
            rec.log(path, rr.Transform3D(translation=data.xpos[b], quaternion=_quat_xyzw(data.xquat[b])))


def log_camera(rec, name: str, K: np.ndarray, T_world_cam: np.ndarray, rgb: np.ndarray,
               depth: np.ndarray | None = None) -> str:
    """The camera's pose, pinhole and image (OpenCV axes: x right, y down, z forward); returns the
    image's entity path, under which 2D overlays land on the image."""
    rr = _rr()
    base = f"world/cameras/{name}"
    rec.log(base, rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]))
    h, w = rgb.shape[:2]
    rec.log(f"{base}/image", rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF))
    rec.log(f"{base}/image", rr.Image(np.ascontiguousarray(rgb)).compress(jpeg_quality=JPEG_QUALITY))
    if depth is not None:
        rec.log(f"{base}/depth", rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF))
        rec.log(f"{base}/depth", rr.DepthImage(np.where(depth < FAR_DEPTH, depth, 0.0).astype(np.float32), meter=1.0))
    return f"{base}/image"


def log_chain(rec, image_path: str | None, chain: AffordanceChain | None, which: str, scale: float = 1.0,
              world: dict[str, np.ndarray] | None = None) -> None:
    """A chain in 2D on its camera's image (pixels times `scale`) and in 3D where it holds world
    points (or `world` gives them: kind -> (k, 3)); affordances it does not select are cleared."""
    rr = _rr()
    colours = ALT_COLOURS if which == "learned" else COLOURS
    for kind in ("object", "grasp", "spatial", "movement"):
        a = None if chain is None else getattr(chain, kind)
        flat = f"{image_path}/{which}/{kind}" if image_path else None
        where = f"world/chain/{which}/{kind}"
        if a is None:
            for p in (flat, where):
                if p:
                    rec.log(p, rr.Clear(recursive=False))
            continue
        c = [colours[kind]]
        if flat and kind == "object":
            rec.log(flat, rr.Boxes2D(array=np.asarray(a.box) * scale, array_format=rr.Box2DFormat.XYXY, colors=c,
                                     labels=[a.name]))
        elif flat and kind == "movement":
            rec.log(flat, rr.LineStrips2D([a.uv * scale], colors=c))
        elif flat:
            rec.log(flat, rr.Points2D(a.uv * scale, colors=c, radii=3.0))
        w = (world or {}).get(kind, a.world)
        if w is not None:
            pts = np.atleast_2d(np.asarray(w, float))
            rec.log(where, rr.LineStrips3D([pts], colors=c, radii=0.004) if kind == "movement"
                    else rr.Points3D(pts, colors=c, radii=0.012))
        else:
            rec.log(where, rr.Clear(recursive=False))


def _text(entry: dict[str, Any], key: str) -> str | None:
    v = entry.get(key)
    if isinstance(v, dict):
        return " ".join(str(v[k]) for k in ("code", "status", "reason") if k in v)
    return None if v is None else str(v)


def log_report(rec, report: dict[str, Any]) -> None:
    """The safety filter's decisions and the verifier's verdicts on the timeline, the checks at the end."""
    rr = _rr()
    for entry in report.get("affordances", []):
        if "t" not in entry:
            continue
        rec.set_time("sim_time", duration=float(entry["t"]))
        f = entry.get("filter")
        if isinstance(f, dict):
            bad = str(f.get("code", "")).startswith("E_")
            rec.log("safety/filter", rr.TextLog(_text(entry, "filter"), level="WARN" if bad else "INFO"))
        given = entry.get("verdicts") or {}
        verdicts = {k: _text(given, k) for k in given if isinstance(given[k], dict)}
        if verdicts:
            rec.log("safety/verdicts", rr.TextLog("; ".join(f"{k}: {v}" for k, v in verdicts.items()), level="INFO"))
        if "fallback" in entry:
            rec.log("safety/filter", rr.TextLog(f"fallback {entry['fallback']}: {entry.get('reason', '')}", level="WARN"))
    end = report.get("execution", {}).get("duration_s")
    if end is not None:
        rec.set_time("sim_time", duration=float(end))
    for c in report.get("checks", []):
        level = {"fail": "ERROR", "error": "ERROR", "warn": "WARN"}.get(c["status"], "INFO")
        rec.log("safety/checks", rr.TextLog(f"{c['id']} [{c['stage']}] {c['status']} {c['code']}: {c['message']}",
                                            level=level))


class RerunRecorder:
    """An episode observer: every EVERY control steps the bodies' poses, the cameras (RGB at SCALE
    times the policy's resolution, with the learned and verified chains drawn on the label camera),
    the planner's next movement, the TCP, the perceived voxels; at the end the executed TCP path and
    the report's filter decisions, verdicts and checks. Writes `path` (.rrd) as it goes."""

    def __init__(self, env, path: Path, *, label: str, cameras: tuple[str, ...] = CAMERAS, every: int = EVERY):
        self.env, self.cameras, self.every = env, cameras, every
        self.rec = open_recording(path, label, cameras)
        self.rec.set_time("sim_time", duration=0.0)
        self.rec.set_time("step", sequence=0)
        self.bodies = log_model(self.rec, env.model)
        self.tcp: list[np.ndarray] = []
        self._voxels = None
        self._state()  # the state at reset

    def _state(self, chain=None, learned=None, width=None, world=None) -> None:
        """The bodies and the cameras now, with the chains on their camera."""
        env = self.env
        self.rec.set_time("sim_time", duration=env.t)
        self.rec.set_time("step", sequence=env.monitor.steps)
        log_bodies(self.rec, self.bodies, env.data)
        for cam in self.cameras:
            w, h = SCALE * env.config.width, SCALE * env.config.height
            frame = env.render(cam, width=w, height=h)
            image = log_camera(self.rec, cam, frame.K, frame.T_world_cam, frame.rgb)
            shown = chain if chain is not None else learned
            if shown is not None and shown.camera == cam and width:
                log_chain(self.rec, image, chain, "verified" if learned is not None else "policy", w / width, world)
                if learned is not None:
                    log_chain(self.rec, image, learned, "learned", w / width)

    def on_step(self, actor) -> None:
        rr, env = _rr(), self.env
        self.tcp.append(env.tcp_pose()[:3, 3].copy())
        if env.monitor.steps % self.every:
            return
        verdicts = getattr(actor, "last_verdicts", None) or {}
        world = {k: v.world for k, v in verdicts.items() if getattr(v, "usable", False) and v.world is not None}
        self._state(actor.last_chain, actor.last_learned_chain, actor.chain_width, world)
        planned = actor.preview_tcp
        self.rec.log("world/tcp/planned", rr.LineStrips3D([planned], colors=[COLOURS["movement"]], radii=0.003)
                     if planned is not None and len(planned) >= 2 else rr.Clear(recursive=False))
        points = actor.preview_points or {}
        self.rec.log("world/tcp/targets", rr.Points3D(np.array(list(points.values())).reshape(-1, 3), radii=0.012,
                                                      labels=list(points)) if points else rr.Clear(recursive=False))
        self.rec.log("world/tcp/now", rr.Points3D([self.tcp[-1]], radii=0.01, colors=[(255, 255, 255)]))
        voxels = getattr(actor, "perceived_points", None)
        if voxels is not None and (self._voxels is None or len(voxels) != len(self._voxels)):
            self._voxels = voxels
            self.rec.log("world/perceived", rr.Points3D(voxels, radii=0.005, colors=[(150, 150, 150)]))

    def finish(self, report=None) -> None:
        """The executed TCP path, at the episode's end (the observers' hook)."""
        rr = _rr()
        self.rec.set_time("sim_time", duration=self.env.t)
        self.rec.set_time("step", sequence=self.env.monitor.steps)
        if len(self.tcp) >= 2:
            self.rec.log("world/tcp/executed", rr.LineStrips3D([np.array(self.tcp)], colors=[(255, 255, 255)],
                                                               radii=0.002))

    def close(self, report: dict[str, Any]) -> None:
        """The finished episode report's filter decisions, verdicts and checks; the file completed."""
        log_report(self.rec, report)
        self.rec.flush()
        self.rec.disconnect()


def log_demo(path: Path, arrays: dict[str, Any], attrs: dict[str, Any], name: str) -> None:
    """A recorded demo (the HDF5 layout's arrays) as a recording: each step's cameras with depth and
    pose, the labels in 2D on the label camera and the movement in 3D, joint positions and actions
    as scalars, on the timelines `step` and `sim_time`."""
    from coa_hybrid.affordances.text import parse

    rr = _rr()
    obs, aff = arrays["obs"], arrays["affordance"]
    cams = cameras_of(obs)
    rec = open_recording(path, name, tuple(cams), rows=("robot",))
    label = str(attrs.get("label_camera", cams[0]))
    dt = float(attrs.get("control_dt", 0.02)) * int(attrs.get("record_every", EVERY))
    texts = [t.decode() if isinstance(t, bytes) else str(t) for t in aff["text"]]
    for t in range(len(arrays["actions"])):
        rec.set_time("step", sequence=t)
        rec.set_time("sim_time", duration=t * dt)
        for cam in cams:
            if f"{cam}_T_world_cam" in obs and f"{cam}_K" in attrs:
                image = log_camera(rec, cam, np.asarray(attrs[f"{cam}_K"]), obs[f"{cam}_T_world_cam"][t], obs[f"{cam}_rgb"][t],
                                   obs[f"{cam}_depth"][t] if f"{cam}_depth" in obs else None)
            else:
                image = f"world/cameras/{cam}/image"
                rec.log(image, rr.Image(np.ascontiguousarray(obs[f"{cam}_rgb"][t])).compress(jpeg_quality=JPEG_QUALITY))
            if cam == label and texts[t]:
                log_chain(rec, image, parse(texts[t], camera=cam).chain, "label")
        if "movement_world" in aff and np.isfinite(aff["movement_world"][t]).all():
            rec.log("world/chain/label/movement", rr.LineStrips3D([aff["movement_world"][t]], radii=0.004,
                                                                   colors=[COLOURS["movement"]]))
        for j, v in enumerate(obs["proprio"][t][:9]):
            rec.log(f"robot/state/{j}", rr.Scalars(float(v)))
        for j, v in enumerate(arrays["actions"][t]):
            rec.log(f"robot/action/{j}", rr.Scalars(float(v)))
    rec.flush()
    rec.disconnect()
