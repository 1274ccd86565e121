"""A step slider with play/pause: the time axis shared by the data and rollout views.

Playing advances one step every `dt` seconds (0.1 s = the clips' frame time) on a daemon thread and
wraps around; moving the slider by hand or from code calls the same `on_step` callback.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import viser


class Timeline:
    """GUI slider over steps [first, last] with a play checkbox; `on_step(t)` redraws step t."""

    def __init__(self, server: viser.ViserServer, first: int, last: int, on_step: Callable[[int], None],
                 dt: float = 0.1, label: str = "step") -> None:  # fmt: skip
        if last < first:
            raise ValueError(f"timeline: last step {last} before first {first}")
        self.first, self.last, self.dt = first, last, dt
        self._on_step = on_step
        self.slider = server.gui.add_slider(label, min=first, max=max(last, first + 1), step=1, initial_value=first,
                                            hint="time step (0.1 s each)")  # fmt: skip
        self.play = server.gui.add_checkbox("play", False, hint="advance one step every 0.1 s")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.slider.on_update(lambda _: self._on_step(self.step))
        self.play.on_update(lambda _: self._start() if self.play.value else None)

    @property
    def step(self) -> int:
        return int(min(max(self.slider.value, self.first), self.last))

    def set_range(self, first: int, last: int) -> None:
        """New step range (a clip with another length); the slider moves to `first`."""
        self.first, self.last = first, last
        self.slider.min, self.slider.max = first, max(last, first + 1)
        self.slider.value = first

    def set_step(self, step: int) -> None:
        """Move the slider (and so the scene) to `step`."""
        if not self.first <= step <= self.last:
            raise ValueError(f"step: expected {self.first}..{self.last}, got {step}")
        if int(self.slider.value) == step:
            self._on_step(step)  # the slider skips callbacks for an unchanged value; redraw anyway
        else:
            self.slider.value = step

    def _start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._thread = threading.Thread(target=self._run, name="pointworld-timeline", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self.play.value and not self._stop.wait(self.dt):
            if not self.play.value:
                break
            nxt = self.step + 1
            self.slider.value = self.first if nxt > self.last else nxt

    def close(self) -> None:
        self._stop.set()
        self.play.value = False
