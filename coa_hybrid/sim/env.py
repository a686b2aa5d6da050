"""The MuJoCo environment: `reset(seed)`, `step(action)`, observations on demand.

Control runs at `control_dt`, a whole multiple of the physics step. An action is
7 joint position targets [rad] and a gripper opening width [m]. Inside a control
step the servo target moves linearly from the previous target to the new one,
with the implied velocity fed forward through the servo's damping term, so a
smooth commanded trajectory is tracked without lag. Commands outside the joint
limits or not finite are rejected (`UnsafeCommandError`), never clamped.

The environment also monitors execution: robot contacts with anything but the
task's manipulands, protected-object contacts and displacement, MuJoCo warnings.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from coa_hybrid.constants import ACTION_DIM, CONTROL_DT, GRIPPER_WIDTH_MAX, PHYSICS_DT, PROPRIO_DIM, gripper_closed
from coa_hybrid.errors import ConfigError, UnsafeCommandError, UserInputError
from coa_hybrid.sim.monitor import ContactScene, ExecutionMonitor
from coa_hybrid.sim.rendering import Later, Renderers
from coa_hybrid.sim.scene import build_base_spec, object_of_geom
from coa_hybrid.sim.variants import apply_dressing, dressing_rng, sample_dressing
from coa_hybrid.tasks.base import Task
from robots.cameras import CAMERAS, PinholeCamera, intrinsics_matrix, mujoco_to_opencv
from robots.description import TCP_FRAME
from robots.limits import FINGER_JOINT_NAMES, FINGER_MAX, FRANKA_LIMITS, HOME_Q, JOINT_NAMES
from robots.mujoco_panda import FINGER_PAD_HALF, ROBOT_CONTYPE, SERVO_LEAD

#: Finger speed of the Franka Hand [m/s]: the gripper moves its fingers at this rate towards the command.
GRIPPER_SPEED = 0.05


@dataclass(frozen=True)
class EnvConfig:
    """control_dt, physics_dt [s] (control a whole multiple of physics); width/height: camera
    image size [px]; settle_time: simulated time the scene settles at reset [s]; shadows: cast
    shadows in observation images (10x slower to render in software); samples: multisampling
    (MSAA) of the colour images, 0 off (fourfold costs about 2x a frame in software; depth and
    segmentation come out the same bits without it, and are rendered without it)."""

    control_dt: float = CONTROL_DT
    physics_dt: float = PHYSICS_DT
    width: int = 128
    height: int = 128
    settle_time: float = 0.3
    shadows: bool = False
    samples: int = 4

    def __post_init__(self) -> None:
        if self.physics_dt <= 0 or self.control_dt <= 0:
            raise ConfigError("control_dt and physics_dt must be > 0 s")
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                f"control_dt ({self.control_dt} s) must be a whole multiple of physics_dt ({self.physics_dt} s)")
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"camera images must be at least 16x16 px, got {self.width}x{self.height}")
        if self.samples not in (0, 2, 4, 8):
            raise ConfigError(f"samples (MSAA) must be 0, 2, 4 or 8, got {self.samples}")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.physics_dt))


#: multisampling (MSAA) of videos' and figures' colour images (observations': EnvConfig.samples)
FIGURE_SAMPLES = 4


SEG_BACKGROUND = -1
SEG_ROBOT = -2


@dataclass(frozen=True)
class CameraFrame:
    """One camera's images: rgb (H, W, 3) uint8, depth (H, W) float32 [m], seg (H, W) int32
    (scene-object index into `Environment.object_names`, SEG_ROBOT (-2) for the robot,
    SEG_BACKGROUND (-1) for anything else);
    K (3, 3) intrinsics [px]; T_world_cam (4, 4), OpenCV axes."""

    K: np.ndarray
    T_world_cam: np.ndarray
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    seg: np.ndarray | None = None
    name: str = ""
    width: int = 0
    height: int = 0

    @property
    def camera(self) -> PinholeCamera:
        return PinholeCamera(self.name, self.K, self.T_world_cam, self.width, self.height)


@dataclass(frozen=True)
class Observation:
    """t [s]; proprio (16,) = q (7) [rad], fingers (2) [m], qd (7) [rad/s]; T_world_tcp (4, 4);
    cameras: name -> CameraFrame (only those asked for)."""

    t: float
    proprio: np.ndarray
    T_world_tcp: np.ndarray
    cameras: dict[str, CameraFrame] = field(default_factory=dict)

    @property
    def q(self) -> np.ndarray:
        return self.proprio[:7]

    @property
    def gripper_width(self) -> float:
        return float(self.proprio[7] + self.proprio[8])


class Environment:
    """One task in MuJoCo. Build with a task and a config; `reset(seed)` builds the episode's scene."""

    def __init__(self, task: Task, config: EnvConfig = EnvConfig()):
        self.task = task
        self.config = config
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.layout = None
        self.seed: int | None = None
        self._renderers = Renderers()

    # ---- episode -----------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        self.close()
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        self.layout = self.task.sample_layout(rng)
        self.instruction = self.task.instructions(self.layout).choose(rng)
        spec = build_base_spec(CAMERAS)
        spec.option.timestep = self.config.physics_dt
        before = {b.name for b in spec.worldbody.bodies}
        self.task.build_scene(spec, self.layout)
        moved = tuple(self.task.manipulands(self.layout))
        regions = [self.task.placement_region(self.layout, o) for o in moved]
        self.dressing = sample_dressing(self.task.variant, dressing_rng(self.seed), spec,
                                        [b.name for b in spec.worldbody.bodies if b.name not in before], moved,
                                        [(np.array(r.centre_xy), np.array(r.half_xy)) for r in regions])
        apply_dressing(spec, self.dressing)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        self._arm_qpos = np.array([m.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._arm_dof = np.array([m.joint(n).dofadr[0] for n in JOINT_NAMES])
        self._finger_qpos = np.array([m.joint(n).qposadr[0] for n in FINGER_JOINT_NAMES])
        self._finger_dof = np.array([m.joint(n).dofadr[0] for n in FINGER_JOINT_NAMES])
        self._arm_act = np.array([m.actuator(n).id for n in JOINT_NAMES])
        self._grip_act = m.actuator("gripper").id
        self._tcp_site = m.site(TCP_FRAME).id
        self._light_shadows = m.light_castshadow.copy()
        self._robot_geom = m.geom_contype == ROBOT_CONTYPE
        self._pad_geoms = np.array([g for g in range(m.ngeom) if self._robot_geom[g]
                                    and np.allclose(m.geom_size[g], FINGER_PAD_HALF)])
        self._geom_object = [object_of_geom(m, g) for g in range(m.ngeom)]
        self.object_names = sorted({o for o in self._geom_object if o is not None})
        self.camera_names = [m.camera(i).name for i in range(m.ncam)]
        self._ctrl_lo, self._ctrl_hi = m.actuator_ctrlrange[self._arm_act].T.copy()
        # segmentation geom id (+1, -1 = background) -> scene-object index, SEG_ROBOT, SEG_BACKGROUND
        self._seg_lut = np.array([SEG_BACKGROUND] + [
            self.object_names.index(o) if o is not None else (SEG_ROBOT if self._robot_geom[g] else SEG_BACKGROUND)
            for g, o in enumerate(self._geom_object)], dtype=np.int32)
        self._contacts = ContactScene(self._robot_geom, self._geom_object, frozenset(moved),
                                      frozenset(self.protected()), m)
        d.qpos[self._arm_qpos] = HOME_Q
        d.qpos[self._finger_qpos] = FINGER_MAX
        d.ctrl[self._arm_act] = HOME_Q
        d.ctrl[self._grip_act] = FINGER_MAX
        self.task.initial_state(m, d, self.layout)
        mujoco.mj_forward(m, d)
        self._target = HOME_Q.copy()
        self._gripper = GRIPPER_WIDTH_MAX
        for _ in range(int(round(self.config.settle_time / self.config.physics_dt))):
            mujoco.mj_step(m, d)
        d.time = 0.0
        self._baseline = {o: self.object_position(o) for o in self.protected()}  # in order: the report is byte-stable
        self.monitor = ExecutionMonitor()
        self.monitor.commanded.append(HOME_Q.copy())
        return self.observe()

    def close(self) -> None:
        self._renderers.close()

    # ---- stepping ----------------------------------------------------------------------------
    def validate_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        if a.shape != (ACTION_DIM,):
            raise UnsafeCommandError(f"action must have shape ({ACTION_DIM},) = 7 joint targets + gripper width, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise UnsafeCommandError(f"action has non-finite entries at {np.flatnonzero(~np.isfinite(a)).tolist()}")
        q = a[:7]
        bad = np.flatnonzero((q < FRANKA_LIMITS.q_min) | (q > FRANKA_LIMITS.q_max))
        if bad.size:
            j = int(bad[0])
            raise UnsafeCommandError(
                f"{JOINT_NAMES[j]} target {q[j]:.4f} rad outside [{FRANKA_LIMITS.q_min[j]}, {FRANKA_LIMITS.q_max[j]}]")
        if not 0.0 <= a[7] <= GRIPPER_WIDTH_MAX:
            raise UnsafeCommandError(f"gripper width {a[7]:.4f} m outside [0, {GRIPPER_WIDTH_MAX}]")
        return a

    def step(self, action: np.ndarray) -> Observation:
        """Advance one control step towards `action` (8,); returns proprioception only."""
        a = self.validate_action(action)
        m, d, cfg = self.model, self.data, self.config
        prev, target = self._target, a[:7]
        qd_ref = (target - prev) / cfg.control_dt
        lead = SERVO_LEAD * qd_ref
        grip_from = float(d.ctrl[self._grip_act])
        grip_step = np.clip(a[7] / 2.0 - grip_from, -GRIPPER_SPEED * cfg.control_dt, GRIPPER_SPEED * cfg.control_dt)
        lo, hi = self._ctrl_lo, self._ctrl_hi
        n = cfg.substeps
        for k in range(1, n + 1):
            cmd = prev + (target - prev) * (k / n) + lead
            clamped = np.clip(cmd, lo, hi)
            self.monitor.clamped_controls += int(np.any(clamped != cmd))
            d.ctrl[self._arm_act] = clamped
            d.ctrl[self._grip_act] = grip_from + grip_step * (k / n)
            mujoco.mj_step(m, d)
            self.monitor.watch(d, self._contacts)
        self.task.after_step(m, d, self.layout)
        if gripper_closed(a[7]) and not gripper_closed(self._gripper):
            self.monitor.record_closing(self.t, d.site_xpos[self._tcp_site], self.object_position,
                                        self._contacts.allowed)
        self._target, self._gripper = target.copy(), float(a[7])
        self.monitor.steps += 1
        self.monitor.commanded.append(target.copy())
        frac = np.abs(d.qvel[self._arm_dof]) / FRANKA_LIMITS.qd_max
        j = int(np.argmax(frac))
        if frac[j] > self.monitor.max_qd_fraction:
            self.monitor.max_qd_fraction, self.monitor.max_qd_joint = float(frac[j]), JOINT_NAMES[j]
        return self.observe()

    # ---- state -------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._arm_qpos].copy()

    @property
    def control_dt(self) -> float:
        """The control step [s]."""
        return self.config.control_dt

    @property
    def commanded_q(self) -> np.ndarray:
        return self._target.copy()

    @property
    def commanded_gripper(self) -> float:
        """The gripper opening width last commanded [m]."""
        return self._gripper

    def object_position(self, obj: str) -> np.ndarray:
        return self.data.xpos[self.model.body(obj).id].copy()

    def protected(self) -> tuple[str, ...]:
        """The objects the robot must not disturb: the task's and the variant's distractors."""
        return tuple(self.task.protected(self.layout)) + self.dressing.distractor_names

    def displacements(self) -> dict[str, float]:
        """Displacement [m] of each protected object since reset."""
        return {o: float(np.linalg.norm(self.object_position(o) - p0)) for o, p0 in self._baseline.items()}

    def disturbed(self) -> dict[str, str]:
        """Protected objects that were touched or moved past the task's threshold, with why."""
        out = {o: "touched by the robot" for o in self.monitor.protected_contacts}
        for o, dist in self.displacements().items():
            if dist > self.task.disturb_threshold and o not in out:
                out[o] = f"moved {dist * 1000:.1f} mm"
        return out

    def success(self) -> bool:
        return bool(self.task.success(self.model, self.data, self.layout))

    def finger_speed(self) -> float:
        """The faster finger's speed [m/s]: ~0 once the gripper has closed on something, or on
        nothing, or has opened; up to the Franka Hand's speed while the fingers still move."""
        return float(np.abs(self.data.qvel[self._finger_dof]).max())

    def finger_pad_positions(self) -> np.ndarray:
        """World centres (2, 3) [m] of the left and right rubber finger tips."""
        return self.data.geom_xpos[self._pad_geoms].copy()

    def tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self._tcp_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self._tcp_site]
        return T

    def proprio(self) -> np.ndarray:
        d = self.data
        out = np.empty(PROPRIO_DIM)
        out[:7] = d.qpos[self._arm_qpos]
        out[7:9] = d.qpos[self._finger_qpos]
        out[9:16] = d.qvel[self._arm_dof]
        return out

    # ---- observation -------------------------------------------------------------------------
    def camera_matrices(self, camera: str, width: int | None = None, height: int | None = None):
        """(K (3, 3), T_world_cam (4, 4)) of a camera at the current state."""
        m, d = self.model, self.data
        w, h = width or self.config.width, height or self.config.height
        cid = m.camera(camera).id
        return intrinsics_matrix(float(m.cam_fovy[cid]), w, h), mujoco_to_opencv(d.cam_xpos[cid], d.cam_xmat[cid])

    def camera(self, name: str, width: int | None = None, height: int | None = None) -> PinholeCamera:
        """The calibrated camera at the current state (images of the config's size by default)."""
        w, h = width or self.config.width, height or self.config.height
        K, T = self.camera_matrices(name, w, h)
        return PinholeCamera(name, K, T, w, h)

    def render(self, camera: str, *, rgb: bool = True, depth: bool = False, seg: bool = False,
               width: int | None = None, height: int | None = None, shadows: bool | None = None,
               samples: int | None = None) -> CameraFrame:
        """Images of one camera at the current state. Shadows cost ~10x in software rendering:
        off for observations (EnvConfig.shadows), on for videos and figures; so does
        multisampling of the colour image, less (`samples`, default EnvConfig.samples); depth and
        segmentation are rendered without it (the same bits)."""
        later = self.render_later(camera, rgb=rgb, depth=depth, width=width, height=height, shadows=shadows,
                                  samples=samples)
        if not seg:
            return later.result()
        w, h = width or self.config.width, height or self.config.height
        r = self._renderers.get(self.model, w, h, 0)
        r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=camera)
        ids = r.render()
        r.disable_segmentation_rendering()
        geom_id = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
        return replace(later.result(), seg=self._seg_lut[geom_id + 1])

    def render_later(self, camera: str, *, rgb: bool = True, depth: bool = False, width: int | None = None,
                     height: int | None = None, shadows: bool | None = None, samples: int | None = None) -> Later:
        """`render`'s colour and depth of the current state drawn now and read when asked for
        (`result()`: the CameraFrame): the software rasterizer works on them meanwhile
        (`coa_hybrid.sim.rendering`). The same images as `render`'s."""
        if camera not in self.camera_names:
            raise UserInputError(f"unknown camera {camera!r}; valid cameras: {', '.join(self.camera_names)}")
        w, h = width or self.config.width, height or self.config.height
        self.model.light_castshadow[:] = self._light_shadows & (self.config.shadows if shadows is None else shadows)
        K, T = self.camera_matrices(camera, w, h)
        m, d = self.model, self.data
        colour = self._renderers.draw(m, d, camera, w, h, self.config.samples if samples is None else samples,
                                      False) if rgb else None
        far = self._renderers.draw(m, d, camera, w, h, 0, True) if depth else None
        return Later(lambda: CameraFrame(K, T, rgb=None if colour is None else colour.pixels(),
                                         depth=None if far is None else far.pixels(), name=camera, width=w,
                                         height=h))

    def observe(self, cameras: tuple[str, ...] = (), *, rgb: bool = True, depth: bool = False,
                seg: bool = False) -> Observation:
        """Proprioception always; images only for the cameras asked for."""
        frames = {c: self.render(c, rgb=rgb, depth=depth, seg=seg) for c in cameras}
        return Observation(self.t, self.proprio(), self.tcp_pose(), frames)
