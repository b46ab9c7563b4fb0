"""Long operators in stages, without a frozen UI: progress in the status bar, Esc cancels.

An operator using :class:`StagedOperator` returns its work from :meth:`stages`: a list of
:class:`Stage` (a label and a function of a shared ``state`` dict) and the dict it starts from. A
stage with ``thread=True`` is pure ``disco_core`` work (it must not touch ``bpy``) and runs in a
worker thread; the others run on the main thread (reading or writing Blender data, rendering).
Invoked from the UI the operator is modal: a timer starts each stage in turn, shows
``wm.progress_*`` and a status text, and keeps the interface responsive while a worker computes; Esc
cancels between stages (a worker that is already running finishes in the background and its result
is dropped — ``disco_core`` calls cannot be interrupted). Executed from a script
(``bpy.ops.disco.x()``, the tests, headless Blender) all stages run at once. A
:class:`~disco_core.errors.DiscoError` in any stage becomes ``self.report({'ERROR'}, ...)`` and
``{'CANCELLED'}``.
"""
import threading
import time
from dataclasses import dataclass
from typing import Callable

from ..disco_core.errors import DiscoError

#: seconds between the modal operator's timer events
TICK_S = 0.1


@dataclass
class Stage:
    label: str
    run: Callable[[dict], None]
    thread: bool = False


def _status(context, text):
    ws = getattr(context, "workspace", None)
    if ws is not None:
        ws.status_text_set(text)


class StagedOperator:
    """Mixin for a ``bpy.types.Operator``: implement :meth:`stages` and :meth:`finish`."""

    def stages(self, context) -> tuple[list, dict]:  # pragma: no cover - implemented by each operator
        raise NotImplementedError

    def finish(self, context, state: dict) -> None:  # pragma: no cover
        raise NotImplementedError

    # --- script / headless: everything at once
    def execute(self, context):
        try:
            stages, state = self.stages(context)
            for st in stages:
                t = time.perf_counter()
                st.run(state)
                state.setdefault("seconds", {})[st.label] = time.perf_counter() - t
            self.finish(context, state)
        except DiscoError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}

    # --- UI: modal, one stage per timer tick, workers in threads
    def invoke(self, context, event):
        try:
            self._stages, self._state = self.stages(context)
        except DiscoError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._i, self._worker, self._error, self._t = 0, None, None, time.perf_counter()
        wm = context.window_manager
        wm.progress_begin(0, len(self._stages))
        self._timer = wm.event_timer_add(TICK_S, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _work(self, st):
        try:
            st.run(self._state)
        except DiscoError as exc:
            self._error = exc
        except Exception as exc:  # noqa: BLE001 - carried to the main thread and re-raised there
            self._error = exc

    def _cleanup(self, context):
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        _status(context, None)

    def cancel(self, context):
        self._cleanup(context)

    def modal(self, context, event):
        if event.type == "ESC":
            self._cleanup(context)
            self.report({"WARNING"}, f"{self.bl_label}: cancelled")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self._worker is not None:
            if self._worker.is_alive():
                st = self._stages[self._i]
                _status(context, f"DISCO {self.bl_label}: {st.label} ({time.perf_counter() - self._t:.0f} s) "
                                 f"— Esc to cancel")
                return {"RUNNING_MODAL"}
            self._worker = None
            self._done_stage()
        if self._error is not None:
            self._cleanup(context)
            if isinstance(self._error, DiscoError):
                self.report({"ERROR"}, str(self._error))
                return {"CANCELLED"}
            raise self._error
        if self._i >= len(self._stages):
            self._cleanup(context)
            try:
                self.finish(context, self._state)
            except DiscoError as exc:
                self.report({"ERROR"}, str(exc))
                return {"CANCELLED"}
            return {"FINISHED"}
        st = self._stages[self._i]
        context.window_manager.progress_update(self._i)
        _status(context, f"DISCO {self.bl_label}: {st.label} ({self._i + 1}/{len(self._stages)}) — Esc to cancel")
        self._t = time.perf_counter()
        if st.thread:
            self._worker = threading.Thread(target=self._work, args=(st,), daemon=True)
            self._worker.start()
        else:
            self._work(st)
            self._done_stage()
        return {"RUNNING_MODAL"}

    def _done_stage(self):
        st = self._stages[self._i]
        self._state.setdefault("seconds", {})[st.label] = time.perf_counter() - self._t
        self._i += 1
