"""Everything TensorRT, on the robot: version compatibility, building, calibration, sidecars, the runner.

Engines are tied to the TensorRT version and GPU that built them, so building runs on the target
too: ``compat.py`` (imports and version differences), ``build.py`` (Polygraphy engine building),
``calibrator.py`` (implicit-INT8 calibration cache and Polygraphy's data loader), ``fp16.py`` (the
fp16 ONNX copy for strongly typed TensorRT, needs ``onnx``), ``engine_info.py`` (engine sidecars)
and ``runner.py`` (the engine runner). Imports no TensorRT at import time; :func:`compat.import_tensorrt`
does, when an engine is built or run. The toolchain's only addition is ``edgeq build-engine``'s
calibration heightmaps (:mod:`edgeq.engine`).
"""
