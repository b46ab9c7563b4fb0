"""Live relighting: the model follows the scene's lights, world and occluders by itself (bpy adapter; the
relight is :func:`operators.relight.relight_stages`, paper §8).

With ``Scene.disco.live_relight`` on:

- **edits** (a light moved, its power or colour changed, the world changed, an occluder moved) reach
  :func:`on_depsgraph_update`, which notes the time; the relight's own writes (the model's mesh, images
  and material) are not edits. :func:`tick` (a ``bpy.app.timers`` timer, every :data:`TICK_S`) starts a
  relight when none is running and the last edit is :data:`DEBOUNCE_S` old (the burst of updates one drag
  step makes is one relight): the lights are read on the main thread, the work runs in a worker thread —
  **coarse first** (the global term alone), then **refined** (the full model) unless another edit came
  meanwhile — environments in both through the precomputed spherical-harmonic transfer
  (:mod:`disco_core.render.env_transfer`; the *Relight* button integrates them exactly, seconds per sky) — and each result is written on the main thread
  when it is ready, so the UI never waits. While a lamp is dragged the model follows coarse relights as
  fast as they come; the refined one follows when the drag stops (a refined result an edit overtook is dropped).
- **frames** (playback, scrubbing and animation renders): :func:`on_frame_change` relights every model
  synchronously (refined) before the frame is drawn or rendered, so a moving light renders its own
  lighting on every frame.

:data:`STATS` counts what happened (tests and the status line read it).
"""
import threading
import time

import bpy
from bpy.app.handlers import persistent

#: seconds without an edit before a relight starts (one drag step's burst of depsgraph updates is one edit)
DEBOUNCE_S = 0.02
#: seconds between timer ticks
TICK_S = 0.05
#: what happened: relights started, coarse and refined results written, stale results dropped
STATS = {"started": 0, "coarse": 0, "refined": 0, "dropped": 0, "frames": 0, "last_error": ""}
_STATE = {"dirty_at": None, "job": None, "generation": 0}


def _models(scene):
    return [o for o in scene.objects if o.type == "MESH" and o.disco.role == "MODEL" and o.disco.bundle_path]


def _own_ids(scene) -> set:
    """Names of the ID blocks a relight writes (edits of these are not the user's)."""
    from .relight_node import material_name

    out = set()
    for o in _models(scene):
        out |= {o.name, o.data.name, material_name(o.name), f"{o.name}.disco_local"}
    return out


@persistent
def on_depsgraph_update(scene, depsgraph=None):
    """``depsgraph_update_post``: note an edit of a light, the world or a mesh other than the model's own."""
    if not getattr(scene, "disco", None) or not scene.disco.live_relight:
        return
    own = _own_ids(scene)
    for u in (depsgraph.updates if depsgraph is not None else ()):
        idb = u.id
        name = getattr(idb, "name", "")
        if name in own or isinstance(idb, (bpy.types.Image, bpy.types.Material, bpy.types.NodeTree)):
            continue
        if isinstance(idb, (bpy.types.Light, bpy.types.World)) or (
                isinstance(idb, bpy.types.Object) and idb.type in ("LIGHT", "MESH") and (u.is_updated_transform or
                                                                                      u.is_updated_geometry)) \
                or isinstance(idb, bpy.types.Mesh):
            mark_dirty()
            return


def mark_dirty() -> None:
    """An edit happened now (the next :func:`tick` after :data:`DEBOUNCE_S` relights)."""
    _STATE["dirty_at"] = time.monotonic()
    _STATE["generation"] += 1


def _start(context) -> None:
    from ..disco_core.render.env_transfer import EnvironmentTransfer
    from ..disco_core.render.relight import relight_full
    from ..operators.relight import open_model, relight_stages

    jobs = []
    for obj in _models(context.scene):
        _, state = relight_stages(context, obj, "BOTH", True)  # reads the scene: main thread
        jobs.append(state)
    gen = _STATE["generation"]
    results = []  # (phase, state) appended by the worker, written by tick()

    def work():
        try:
            for s in jobs:
                model = open_model(s["bundle"])
                s["model"], s["t_open"] = model, 0.0
                env = any(l.type == "environment" for l in s["lights"])
                transfer = EnvironmentTransfer.build(model, occluders=s["occluders"]) if env and \
                    getattr(model, "atlas", None) is not None else None
                s["transfer"] = transfer
                t = time.perf_counter()
                coarse = relight_full(model, s["lights"], ("global",), True, env_transfer=transfer,
                                      occluders=s["occluders"]).summed()
                results.append(("coarse", dict(s, relit=coarse, t_relight=time.perf_counter() - t)))
            for s in jobs:
                if gen != _STATE["generation"]:
                    return  # edited meanwhile: the next relight starts coarse again
                t = time.perf_counter()
                fine = relight_full(s["model"], s["lights"], ("local", "global"), True, env_transfer=s["transfer"],
                                    occluders=s["occluders"]).summed()
                results.append(("refined", dict(s, relit=fine, t_relight=time.perf_counter() - t)))
        except Exception as exc:  # reported on the main thread by tick()
            results.append(("error", exc))

    th = threading.Thread(target=work, name="disco-live-relight", daemon=True)
    _STATE["job"] = (th, results, gen, [0])
    STATS["started"] += 1
    th.start()


def _write(phase: str, s: dict) -> None:
    from ..operators.relight import apply_relit

    obj = bpy.data.objects.get(s["obj_name"])
    if obj is None:
        return
    apply_relit(obj, s["model"], s["relit"], s["mm"])
    obj["disco_relight"] = {"lights": [l.name for l in s["lights"]], "types": [l.type for l in s["lights"]],
                            "terms": list(s["relit"].terms), "live": phase, "seconds_relight": s["t_relight"],
                            "occluders": [m.name for m in s["occluders"]]}
    STATS[phase] += 1


def tick(context=None):
    """The timer: write finished results, start a debounced relight. Returns the next interval."""
    context = context or bpy.context
    job = _STATE["job"]
    if job is not None:
        th, results, gen, done = job
        while done[0] < len(results):
            phase, s = results[done[0]]
            done[0] += 1
            if phase == "error":
                STATS["last_error"] = str(s)
                print(f"DISCO live relight: {s}")
            elif phase == "refined" and gen != _STATE["generation"]:
                STATS["dropped"] += 1  # an edit came after this relight started: a newer one follows
            else:
                _write(phase, s)  # a coarse result is newer than what is shown, even if an edit followed
        if not th.is_alive() and done[0] >= len(results):
            _STATE["job"] = None
    scene = context.scene
    if _STATE["job"] is None and _STATE["dirty_at"] is not None and scene.disco.live_relight and \
            time.monotonic() - _STATE["dirty_at"] >= DEBOUNCE_S:
        _STATE["dirty_at"] = None
        try:
            _start(context)
        except Exception as exc:  # a scene disco cannot relight (e.g. an unreadable world): say so, keep going
            STATS["last_error"] = str(exc)
            print(f"DISCO live relight: {exc}")
    return TICK_S if scene.disco.live_relight else None


def wait(context=None, timeout_s: float = 60.0) -> None:
    """Run :func:`tick` until no relight is pending or running (scripts and tests: no event loop runs timers)."""
    t0 = time.monotonic()
    while (_STATE["job"] is not None or _STATE["dirty_at"] is not None) and time.monotonic() - t0 < timeout_s:
        tick(context)
        time.sleep(0.01)


@persistent
def on_frame_change(scene, depsgraph=None):
    """``frame_change_post``: relight every model for the new frame, synchronously (module docstring)."""
    if not getattr(scene, "disco", None) or not scene.disco.live_relight:
        return
    from ..operators.relight import relight_stages

    ctx = bpy.context
    for obj in _models(scene):
        stages, state = relight_stages(ctx, obj, "BOTH", True)
        for st in stages:
            st.run(state)
    STATS["frames"] += 1
    _STATE["dirty_at"] = None  # the frame's own relight is current


def toggled(self, context):
    """``Scene.disco.live_relight`` update: start the timer and relight once, or stop."""
    if self.live_relight:
        mark_dirty()
        if not bpy.app.timers.is_registered(tick):
            bpy.app.timers.register(tick, first_interval=TICK_S)


def register() -> None:
    bpy.app.handlers.depsgraph_update_post.append(on_depsgraph_update)
    bpy.app.handlers.frame_change_post.append(on_frame_change)


def unregister() -> None:
    for h, f in ((bpy.app.handlers.depsgraph_update_post, on_depsgraph_update),
                 (bpy.app.handlers.frame_change_post, on_frame_change)):
        if f in h:
            h.remove(f)
    if bpy.app.timers.is_registered(tick):
        bpy.app.timers.unregister(tick)
    _STATE.update(dirty_at=None, job=None)
