"""A live 3D view of the estimated hand over the coil array (matplotlib, about 10 redraws/s).

The view draws in a process of its own: a 3D redraw holds the interpreter for tens of milliseconds, and in a
thread of the adapter's process it would take the interpreter lock from the tracking loop (which then fell
behind the device). The adapter hands it the newest record through a one-slot queue and never waits for it.
It draws with matplotlib's own choice of backend (``MPLBACKEND``, a matplotlibrc, else the first GUI toolkit that
loads on this display); where that choice opens no window (no display) the view is refused before the port opens.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from maghand.errors import MaghandError

if TYPE_CHECKING:
    from maghand.live.settings import AdapterSettings


def view_backend() -> str:
    """The matplotlib backend the view draws with: an interactive one, or the one ``MPLBACKEND`` names outright
    (``MPLBACKEND=agg`` runs the view drawing nowhere, as the headless tests do).

    Raises :class:`MaghandError` where matplotlib finds no window to draw in (no display, or no GUI toolkit).
    """
    import matplotlib
    from matplotlib.backends import BackendFilter, backend_registry

    backend = matplotlib.get_backend().lower()  # resolves matplotlib's choice where none was made
    if backend in backend_registry.list_builtin(BackendFilter.INTERACTIVE) or os.environ.get("MPLBACKEND"):
        return backend
    raise MaghandError(
        f"--view needs a desktop display: matplotlib found no window to draw in (backend {backend!r}; no display "
        "in DISPLAY or WAYLAND_DISPLAY, or no GUI toolkit such as tkinter); use --web PORT for the browser view"
    )


def _view_loop(records: Any, done: Any, backend: str) -> None:
    """The viewer process: draw the newest record with ``backend`` until the window closes or ``done`` is set."""
    import matplotlib

    matplotlib.use(backend)
    import matplotlib.pyplot as plt
    import numpy as np

    from maghand.forward.hand import HandModel
    from maghand.layout import CoilArray
    from maghand.net.run import pose_vector
    from maghand.plots import draw_coil_array_3d, draw_skeleton_3d

    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    plt.show(block=False)
    layout = CoilArray()
    try:
        while not done.is_set() and plt.fignum_exists(fig.number):
            try:
                record = records.get(timeout=0.1)
            except queue.Empty:
                plt.pause(0.01)
                continue
            pose = pose_vector(record)
            if not np.all(np.isfinite(pose)):
                continue
            hand = HandModel(side=record.get("hand", "right"))
            ax.cla()
            draw_coil_array_3d(ax, layout)
            draw_skeleton_3d(ax, hand.forward(pose[None]), 0, color="tab:orange", markers=False)
            ax.set(
                xlim=(-130, 130),
                ylim=(-130, 130),
                zlim=(0, 200),
                xlabel="x (mm)",
                ylabel="y (mm)",
                zlabel="z (mm)",
                title=f"frame {record['seq']}  latency {record['latency_ms']:.1f} ms",
            )
            plt.pause(0.1)
    except KeyboardInterrupt:
        pass


def run_with_view(settings: AdapterSettings, run: Callable[..., int]) -> int:
    """Run the adapter loop here and draw its latest pose in a viewer process; closing the window stops both.

    Refused (:func:`view_backend`) before the loop starts where no window can open."""
    backend = view_backend()
    context = mp.get_context("spawn")
    records = context.Queue(maxsize=1)
    done = context.Event()
    viewer = context.Process(target=_view_loop, args=(records, done, backend), daemon=True)
    viewer.start()
    stop = threading.Event()

    def on_pose(record: dict) -> None:
        if not viewer.is_alive():  # the window was closed
            stop.set()
            return
        try:
            records.get_nowait()  # keep only the newest
        except queue.Empty:
            pass
        try:
            records.put_nowait(record)
        except queue.Full:
            pass

    try:
        return run(settings, on_pose, stop)
    finally:
        done.set()
        viewer.join(timeout=5)
        if viewer.is_alive():
            viewer.terminate()
