"""The robot side of TensorRT: version compatibility, engine sidecars and the engine runner.

Imports no TensorRT at import time; :func:`compat.import_tensorrt` does, when an engine is run.
Building engines (parser, builder config, calibration) is toolchain: :mod:`edgeq.trt`.
"""
