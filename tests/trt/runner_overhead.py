"""Python per-call overhead of ``EngineRunner.run`` against a bare ``execute_async_v3`` call.

Run: ``.venv/bin/python tests/trt/runner_overhead.py`` (needs ``cc``). No GPU: the engine is a
strict mock of TensorRT 8.5 whose ``execute_async_v3`` is a plain function returning True, and
the CUDA runtime is a compiled stand-in whose functions return 0 at once (called through ctypes
exactly as libcudart is). So the figure is the Python + ctypes cost edgeq adds around the engine
call on this CPU, NOT GPU time and not copy time. Prints microseconds per call and the load.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
NOOP_CUDART = r"""
#include <string.h>
int cudaGetDeviceCount(int *n) { *n = 1; return 0; }
int cudaSetDevice(int d) { return 0; }
int cudaGetDeviceProperties(char *p, int d) { strcpy(p, "stand-in"); return 0; }
int cudaDeviceGetAttribute(int *v, int a, int d) { *v = a == 75 ? 8 : 7; return 0; }
int cudaMalloc(void **p, size_t n) {
    static char pool[1 << 24]; static size_t used;
    *p = pool + used; used += (n + 255) & ~255UL; return 0;
}
int cudaFree(void *p) { return 0; }
int cudaStreamCreate(void **s) { *s = (void *)0x5000; return 0; }
int cudaStreamDestroy(void *s) { return 0; }
int cudaMemcpyAsync(void *d, const void *s, size_t n, int k, void *st) { return 0; }
int cudaStreamSynchronize(void *s) { return 0; }
"""


def _cudart(work: Path) -> Any:
    from edgeq.runtime.trt import compat

    src, lib = work / "cudart.c", work / "libcudart_standin.so"
    src.write_text(NOOP_CUDART)
    subprocess.run(["cc", "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True)
    return compat.open_cudart(str(lib))  # edgeq's own ctypes signatures


def main() -> int:
    import numpy as np
    from surface_mock import TrtWorld

    from edgeq.runtime.trt.build import EngineOptions, build_engine
    from edgeq.runtime.trt.runner import EngineRunner

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cudart = _cudart(work)
        world = TrtWorld("8.5")
        sys.modules["tensorrt"] = world.trt
        from edgeq.runtime.trt import compat

        compat.load_cudart = lambda purpose="": cudart  # type: ignore[assignment]
        onnx = Path(shutil.copy(HERE.parent / "fixtures" / "tiny-160.onnx", work / "m.onnx"))
        build_engine(onnx, work / "m.engine", EngineOptions("fp16"))
        runner = EngineRunner(work / "m.engine")

        def execute(stream: int) -> bool:
            return True

        runner._execute = execute  # a plain function instead of the mock, so mock overhead is not counted
        batch = np.zeros(runner.in_shape, dtype=np.float32)
        stream, n = runner.stream, 20000
        load = os.getloadavg()
        bare = min(timeit.repeat(lambda: execute(stream), number=n, repeat=5)) / n
        full = min(timeit.repeat(lambda: runner.run(batch), number=n, repeat=5)) / n
        copy = min(timeit.repeat(lambda: runner.h_out.copy(), number=n, repeat=5)) / n
        runner.close()
    print(f"bare execute_async_v3 call: {bare * 1e6:.2f} us")
    print(
        f"EngineRunner.run:           {full * 1e6:.2f} us (of which output copy {copy * 1e6:.2f} us, 51 KB)"
    )
    print(
        f"Python + ctypes overhead:   {(full - bare) * 1e6:.2f} us per decision "
        "(no GPU time in these figures)"
    )
    print(
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
        + (" (taken under load)" if load[0] > 1.5 else "")
    )
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    sys.exit(main())
