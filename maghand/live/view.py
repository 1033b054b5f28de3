"""A live 3D view of the estimated hand over the coil array (matplotlib, about 10 redraws/s)."""

from __future__ import annotations

import queue
import threading


def run_with_view(args, run) -> int:
    """Run the adapter loop in a worker thread and draw its latest pose in the main thread."""
    import matplotlib.pyplot as plt

    from maghand.layout import CoilArray
    from maghand.net.estimator import pose_vector
    from maghand.plots import draw_coil_array_3d, draw_skeleton_3d
    from maghand.forward.hand import HandModel

    latest: queue.Queue = queue.Queue(maxsize=1)

    def on_pose(record):
        if latest.full():
            try:
                latest.get_nowait()
            except queue.Empty:
                pass
        latest.put_nowait(record)

    stop = threading.Event()
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("rc", run(args, on_pose, stop)), daemon=True)
    worker.start()
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    plt.show(block=False)
    hand, layout = HandModel(), CoilArray()
    try:
        while worker.is_alive() and plt.fignum_exists(fig.number):
            try:
                record = latest.get(timeout=0.1)
            except queue.Empty:
                plt.pause(0.01)
                continue
            pose = pose_vector(record)
            hand = HandModel(side=record.get("hand", "right"))
            ax.cla()
            draw_coil_array_3d(ax, layout)
            draw_skeleton_3d(ax, hand.forward(pose[None]), 0, color="tab:orange", markers=False)
            ax.set(xlim=(-130, 130), ylim=(-130, 130), zlim=(0, 200), xlabel="x (mm)", ylabel="y (mm)",
                   zlabel="z (mm)", title=f"frame {record['seq']}  latency {record['latency_ms']:.1f} ms")
            plt.pause(0.1)
    except KeyboardInterrupt:
        pass
    stop.set()
    worker.join(timeout=5)
    return result.get("rc", 0)
