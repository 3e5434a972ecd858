"""Closed loop at the camera rate: frames in, edgeq.Runtime decisions out, timing report.

Runs on the Jetson with the torch-free runtime (numpy, OpenCV, onnxruntime / TensorRT)::

    python3 closed_loop.py MODEL --backend trt-int8 --frames heightmaps/ --hz 30 --seconds 20
    python3 closed_loop.py MODEL --backend trt-fp16 --sim --seconds 20     # needs pybullet

``--frames``: a VPG log or a folder of .npz heightmaps, replayed as a camera at ``--hz``; the loop
decides on the newest frame and drops the frames it had no time for (what a real camera loop
does). ``--sim``: the PyBullet tabletop; each decision is executed and the next heightmap is the
result (the paper's closed loop). Replace ``frames()`` with your camera + ``Runtime.step_camera``
for a real robot. Prints decisions per second and the per-stage timings of the runtime.
"""

from __future__ import annotations

import argparse
import time
from typing import Iterator, Tuple

import numpy as np

import edgeq


def replay(folder: str, hz: float) -> Iterator[Tuple[np.ndarray, np.ndarray]]:
    """Heightmaps of ``folder`` as a camera at ``hz``: always the frame due now (late ones dropped)."""
    from edgeq.data import open_source

    source = open_source(folder)
    start = time.perf_counter()
    while True:
        i = int((time.perf_counter() - start) * hz)
        yield source[i % len(source)]
        next_due = start + (i + 1) / hz
        time.sleep(max(0.0, next_due - time.perf_counter()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help=".engine, .onnx (or .pt with a torch backend)")
    ap.add_argument("--backend", default="auto", help="trt-int8 | trt-fp16 | ort-fp32 | ... (edgeq backends)")
    ap.add_argument("--frames", help="heightmap folder replayed as the camera")
    ap.add_argument("--sim", action="store_true", help="PyBullet tabletop instead of a frame folder")
    ap.add_argument("--hz", type=float, default=30.0, help="camera rate for --frames")
    ap.add_argument("--seconds", type=float, default=20.0, help="how long to run")
    args = ap.parse_args()
    if bool(args.frames) == bool(args.sim):
        ap.error("give exactly one of --frames DIR or --sim")

    rt = edgeq.Runtime(args.model, backend=args.backend)
    print(rt.describe())
    decisions, t0 = 0, time.perf_counter()
    if args.sim:
        from edgeq.sim import SimEnv

        env = SimEnv(seed=0, workspace=rt.spec.workspace, resolution=rt.spec.resolution,
                     heightmap_size=tuple(rt.spec.heightmap_size))
        env.reset()
        while time.perf_counter() - t0 < args.seconds:
            action = rt.step(*env.heightmap())
            env.execute(action)
            decisions += 1
            if env.num_objects_in_workspace() == 0:
                env.reset()
                rt.reset()
        env.close()
    else:
        for color, depth in replay(args.frames, args.hz):
            rt.step(color, depth)
            decisions += 1
            if time.perf_counter() - t0 >= args.seconds:
                break
    wall = time.perf_counter() - t0
    print(f"{decisions} decisions in {wall:.1f} s = {decisions / wall:.1f} per second"
          + (f" (camera {args.hz:g} Hz)" if args.frames else " (including simulated actions)"))
    print(rt.stats_text())
    rt.close()


if __name__ == "__main__":
    main()
