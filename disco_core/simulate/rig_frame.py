"""One frame of the virtual rig for a given physical state (paper §3.2, §4): the camera of the simulated rig.

:func:`disco_core.simulate.rig.simulate_capture` renders a whole capture at once, view by view, with
every laser position of a view in one batch. The simulated *hardware* (``disco_core.rig.simulators``)
needs the other way round: a camera that, when triggered, renders what the object looks like for the
state the devices are physically in — the turntable angle, the galvo deflection and the laser that is
emitting — so that a frame taken at the wrong moment shows what a real camera would have shown.
:class:`FrameRenderer` does that with the same building blocks and the same radiometry as
``simulate_capture`` (``rig._laser_hits``, ``rig._pixels``, :mod:`.lit_image`, :mod:`.effects`)::

    value = value_per_radiance * L,   L(x_o) = Ft_o / pi * sum_s R_d(x_s, x_o) Ft_i(s) P_c(t) w_s

Departures from ``simulate_capture``, and why:

- Noise is drawn from a generator seeded per frame (``seed`` and the frame's ``key``), not from one
  stream for the whole capture: a retaken or resumed frame must be the same frame (the acquisition's
  resume guarantee is tested bit for bit). Without noise effects the frames equal ``simulate_capture``'s
  up to float32 rounding (the deflection on the wire has 6 decimals of a degree).
- Laser drift is evaluated at the time ``t_s`` the caller passes (the acquisition's frame time).
- A deflection whose beam misses the object gives a frame of background (with noise), as on a real rig.
- With ``laser_drift`` the lab-fixed grey reference tile of ``simulate_capture`` is in the scene: the
  beam aimed at it (its deflection) renders the tile's spot (``effects.reference_radiance``), not the object.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from ..constants import CHANNELS
from ..geometry.frames import Camera, Projector, intrinsics, lab_to_world, look_at, projector_lab_to_world
from . import effects as fx
from .lit_image import rd_weighted_sum, render_lit
from .rig import _laser_hits, _pixels, lab_projector
from .scene import Scene

#: a deflection this close (radians) to the drift reference tile's puts the beam on the tile (the wire
#: rounds deflections to 1e-6 degree, 1.7e-8 rad)
TILE_AIM_TOL_RAD = 1e-6


class FrameRenderer:
    """Renders single frames of the virtual rig of ``scene``.

    Per (camera position, turntable angle) the pixel geometry is cached (``cache`` entries, least
    recently used dropped), so a scan that stays at one view renders each frame from one laser ray cast
    and one ``R_d`` sum over the object's pixels.
    """

    def __init__(self, scene: Scene, cache: int = 4):
        self.scene = scene
        self.proj_lab = lab_projector(scene)
        self._cache: OrderedDict = OrderedDict()
        self._n = max(1, int(cache))
        self._ir = fx.Interreflection.build(scene) if scene.has("interreflection") else None
        self._drift = ([fx.DriftCurve(c, scene.drift_amplitude, scene.drift_period_s, float(ph))
                        for c, ph in zip(CHANNELS, fx.drift_phases(scene.seed))]
                       if scene.has("laser_drift") else None)
        self.tile = None                      # the drift reference tile (simulate_capture's), lab-fixed
        if self._drift is not None:
            from .rig import _reference_tile, view_poses

            self.tile = _reference_tile(scene, view_poses(scene))[0]

    # ----------------------------------------------------------------- poses
    def camera(self, camera_index: int, turntable_deg: float) -> Camera:
        """The scene's camera ``camera_index`` in the world (turntable) frame at ``turntable_deg``."""
        cs = self.scene.cameras[int(camera_index)]
        K = intrinsics(cs.width, cs.height, cs.fov_x_deg)
        R, t = lab_to_world(*look_at(cs.position, cs.target), np.radians(float(turntable_deg)))
        return Camera(K, R, t, cs.width, cs.height)

    def projector(self, turntable_deg: float) -> Projector:
        """The projector in the world frame at ``turntable_deg``."""
        return projector_lab_to_world(self.proj_lab, np.radians(float(turntable_deg)))

    def _view(self, camera_index: int, turntable_deg: float):
        key = (int(camera_index), float(turntable_deg))
        hit = self._cache.get(key)
        if hit is None:
            cam = self.camera(camera_index, turntable_deg)
            hit = (cam, _pixels(self.scene, cam), None)
            self._cache[key] = hit
            while len(self._cache) > self._n:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return hit

    # ----------------------------------------------------------------- frames
    def laser_power(self, color: str, t_s: float = 0.0) -> float:
        """Power (mW) of laser ``color`` at time ``t_s`` (drift included when the scene lists it)."""
        c = CHANNELS.index(color)
        p = float(self.scene.laser_power_mw[c])
        if self._drift is not None:
            p *= float(self._drift[c](np.array([t_s]))[0])
        return p

    def render(self, camera_index: int, turntable_deg: float, deflection, color: str | None,
               t_s: float = 0.0, key: tuple[int, ...] = ()) -> np.ndarray:
        """The laser frame ``(H, W) float32`` (frame values).

        ``deflection``: ``(theta_x, theta_y)`` radians (the galvo's optical angle, lab frame) or None;
        ``color``: the laser that emits ("r", "g", "b") or None (beam off: background and noise only);
        ``t_s``: time for the drift; ``key``: non-negative integers naming the frame, which seed its noise.
        """
        scene = self.scene
        cam, pix, _ = self._view(camera_index, turntable_deg)
        model = scene.camera_model
        L = np.zeros((1, cam.height * cam.width))
        on_tile = (self.tile is not None and deflection is not None
                   and np.max(np.abs(np.asarray(deflection, float) - self.tile.deflection)) < TILE_AIM_TOL_RAD)
        if color is not None and on_tile:                   # the beam is on the reference tile
            L[0] = fx.reference_radiance(self.tile, scene.mesh, cam, self.projector(turntable_deg),
                                         np.radians(float(turntable_deg)), scene.beam_radius_mm)
            L *= self.laser_power(color, t_s)
        elif color is not None and deflection is not None:
            c = CHANNELS.index(color)
            grid = np.asarray(deflection, np.float64).reshape(1, 2)
            h = _laser_hits(scene, self.projector(turntable_deg), grid)
            if len(h.lasers):
                resp = rd_weighted_sum(scene.material, h.sub_points, h.sub_entry, h.params, pix.points, pix.params,
                                       channels=(c,))[:, :, 0].astype(np.float64)
                if self._ir is not None:
                    flux = self._ir.entering_flux(scene.material, h.sub_points, h.sub_entry, h.params)
                    kernel = self._ir.pixel_kernel(scene.material, pix.points, pix.params, (c,))[:, :, 0]
                    resp += np.ascontiguousarray(flux[:, :, c]) @ kernel
                resp *= (pix.exit / np.pi)[None, :]
                L[:, pix.idx] = resp
                if scene.has("specular"):
                    g = fx.specular_glints(scene.mesh, cam, h.sub_points, h.sub_normals, h.sub_dirs, h.sub_power,
                                           scene.material.eta)
                    np.add.at(L, (g[0], g[1]), g[2])
                L *= self.laser_power(color, t_s)
        seed = [int(scene.seed) & 0xFFFFFFFF] + [int(k) & 0xFFFFFFFF for k in key]
        L, _ = fx.apply_camera(L, model, scene.effects, np.random.default_rng(seed))
        frame = (np.asarray(L, np.float64) * model.value_per_radiance).astype(np.float32).reshape(cam.height,
                                                                                                   cam.width)
        if scene.frame_storage == "half":
            np.minimum(frame, np.float32(65504.0), out=frame)
        return np.nan_to_num(frame, nan=0.0, posinf=0.0, neginf=0.0)

    def render_lit(self, camera_index: int, turntable_deg: float) -> np.ndarray:
        """The fully lit image ``(H, W, 3) float32`` (spotlights on, lasers off), as ``simulate_capture``."""
        cam, pix, _ = self._view(camera_index, turntable_deg)
        return render_lit(self.scene.mesh, self.scene.material, cam, pix.hit, pix.points, pix.normals,
                          self.scene.camera_model.value_at_full_scale)


__all__ = ["FrameRenderer"]
