"""Offscreen rendering of one model, with frames in flight.

Software OpenGL (Mesa's llvmpipe under EGL) rasterizes in its own threads once the commands of a
frame are flushed, and MuJoCo's `Renderer.render()` waits for that at once. `Stream.draw` sends
a frame's commands and starts the rasterizer; `Stream.read` waits for it and returns the pixels,
as `render()` does. A stream is one OpenGL context of one image size and multisampling; a frame
in flight holds its stream until read, so that several frames (two cameras' colour, one's depth)
are rasterized while the caller draws the next one or computes. The same commands: the same bits
as `render()`.
"""

from __future__ import annotations

import mujoco
import numpy as np
from OpenGL import GL

from coa_hybrid.errors import CoaError

#: The most streams (OpenGL contexts) of one image size and multisampling
STREAMS = 4


class Stream(mujoco.Renderer):
    """mujoco.Renderer (the pinned 4.0.1) with its `render()` in two halves for colour and depth:
    `draw(data, camera)` and `read()`."""

    def draw(self, data: mujoco.MjData, camera: str) -> None:
        """The scene at `data` through `camera` into the framebuffer; the rasterizer started."""
        self.update_scene(data, camera=camera)
        flags = self._scene.flags
        kept = flags.copy()
        if self._depth_rendering:  # as render(): segmented rendering, for depth accurate at far distances
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            self._gl_context.make_current()
            mujoco.mjr_render(self._rect, self._scene, self._mjr_context)
            GL.glFlush()
        finally:
            np.copyto(flags, kept)

    def read(self) -> np.ndarray:
        """The drawn frame: (H, W, 3) uint8 colour, or (H, W) float32 depth [m] (`render()`'s)."""
        self._gl_context.make_current()
        if not self._depth_rendering:
            rgb = np.empty((self._height, self._width, 3), np.uint8)
            mujoco.mjr_readPixels(rgb, None, self._rect, self._mjr_context)
            return np.flipud(rgb).copy()
        raw = np.empty((self._height, self._width), np.float32)
        mujoco.mjr_readPixels(None, raw, self._rect, self._mjr_context)
        extent = self._model.stat.extent
        far, near = np.float32(self._model.vis.map.zfar * extent), np.float32(self._model.vis.map.znear * extent)
        z = raw.astype(np.float64)
        if self._scene.camera[0].orthographic:  # render()'s: linear
            z = far - z * (far - near)
        else:  # render()'s reversed-Z perspective inverted, the constants in float32 (as glFrustum's)
            c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
            d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
            z = d / (z + c)
        return np.flipud(z.astype(np.float32)).copy()


class PendingFrame:
    """A frame drawn on a stream and not yet read: `pixels()` reads it, once (the stream is then free)."""

    def __init__(self, stream: Stream, done) -> None:
        self._stream, self._done, self._pixels = stream, done, None

    def pixels(self) -> np.ndarray:
        if self._pixels is None:
            self._pixels = self._stream.read()
            self._done(self)
        return self._pixels


class Later:
    """A value made when first asked for (`result()`), from frames already in flight."""

    def __init__(self, make) -> None:
        self._make, self._made, self._value = make, False, None

    def result(self):
        if not self._made:
            self._value, self._made = self._make(), True
        return self._value


class Renderers:
    """The streams of one model, an OpenGL context each, by image size and multisampling: a frame
    drawn takes a stream no other frame is in flight on (a new one while there are fewer than
    STREAMS; else the longest in flight is read first, and keeps its pixels), a frame read leaves
    it free (`close()` before the model changes). Rendering one frame at a time uses one stream."""

    def __init__(self) -> None:
        self._made: dict[tuple[int, int, int], list[Stream]] = {}
        self._in_flight: dict[int, PendingFrame] = {}  # by id of the stream; in the order drawn

    def get(self, model: mujoco.MjModel, width: int, height: int, samples: int) -> Stream:
        """A stream with no frame in flight."""
        key = (width, height, samples)
        made = self._made.setdefault(key, [])
        free = [r for r in made if id(r) not in self._in_flight]
        if free:
            return free[0]
        if len(made) >= STREAMS:  # every one busy: the longest in flight read (dicts keep the order drawn)
            ours = {id(r) for r in made}
            next(p for i, p in self._in_flight.items() if i in ours).pixels()
            return self.get(model, width, height, samples)
        quality = model.vis.quality
        kept, quality.offsamples = quality.offsamples, samples  # read once, by the context made here
        try:
            made.append(Stream(model, height=height, width=width))
        except mujoco.FatalError as exc:
            raise CoaError(
                "MuJoCo could not create an OpenGL context: set MUJOCO_GL=egl before mujoco is first "
                "imported (import coa_hybrid first, or export it in the shell)") from exc
        finally:
            quality.offsamples = kept
        return made[-1]

    def draw(self, model: mujoco.MjModel, data: mujoco.MjData, camera: str, width: int, height: int, samples: int,
             depth: bool) -> PendingFrame:
        """A frame of `camera` (its colour, or its depth) drawn on a free stream, in flight."""
        r = self.get(model, width, height, samples)
        if depth:
            r.enable_depth_rendering()
        else:
            r.disable_depth_rendering()
        r.draw(data, camera)
        pending = PendingFrame(r, lambda p: self._in_flight.pop(id(r), None))
        self._in_flight[id(r)] = pending
        return pending

    def close(self) -> None:
        for p in list(self._in_flight.values()):
            p.pixels()
        for made in self._made.values():
            for r in made:
                r.close()
        self._made.clear()
