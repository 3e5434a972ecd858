"""Closed loop on the Jetson: ``edgeq.ClosedLoop`` on a camera, a controller loop reading targets.

Runs with the torch-free runtime (numpy, OpenCV, onnxruntime / TensorRT)::

    python3 closed_loop.py MODEL --backend trt-int8 --frames heightmaps/ --hz 30 --seconds 20

``--frames``: a VPG log or a folder of ``.npz`` heightmaps, replayed as a camera at ``--hz``. The
loop decides in a background thread on the newest frame (frames it had no time for are dropped
and counted); the 100 Hz loop below stands for the robot's velocity controller: it reads the
newest smoothed target without ever waiting for inference. On the robot, replace ``replay(...)``
by the camera's read: a callable returning the newest ``(color, depth, stamp)`` heightmap, or an
``edgeq.runtime.closed_loop.Frame`` with the camera's intrinsics and pose. ``edgeq loop`` does
the same with more options (and a moving block in the simulator).
"""

from __future__ import annotations

import argparse
import time

import edgeq
from edgeq.runtime.sources import replay


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help=".engine, .onnx (or .pt with a torch backend)")
    ap.add_argument("--backend", default="auto", help="trt-int8 | trt-fp16 | ort-fp32 | ... (edgeq backends)")
    ap.add_argument("--frames", required=True, help="heightmap folder replayed as the camera")
    ap.add_argument("--hz", type=float, default=30.0, help="camera rate")
    ap.add_argument("--seconds", type=float, default=20.0, help="how long to run")
    args = ap.parse_args()

    from edgeq.data import open_source

    rt = edgeq.Runtime(args.model, backend=args.backend)
    print(rt.describe())
    source = open_source(args.frames)
    for _ in range(3):  # warm-up outside the figures
        rt.step(*source[0], previous=None)
    rt.reset_stats()
    with edgeq.ClosedLoop(rt, replay(source, args.hz)) as loop:
        t0, shown = time.perf_counter(), -30
        while time.perf_counter() - t0 < args.seconds:
            d = loop.latest()  # never blocks
            if d is not None and d.index >= shown + 30:
                shown = d.index
                x, y, z = d.smoothed.position
                print(
                    f"target {d.index}: ({x:+.3f}, {y:+.3f}, {z:+.3f}) m, {d.smoothed.angle_deg:5.1f} deg, "
                    f"frame age {1000 * d.age:.0f} ms"
                )
            time.sleep(0.01)
    print(loop.stats_text())
    rt.close()


if __name__ == "__main__":
    main()
