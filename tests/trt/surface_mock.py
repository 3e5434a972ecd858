"""Strict mocks of a recorded TensorRT Python API surface (``surfaces/<version>.json``).

:func:`strict_tensorrt` makes a ``tensorrt`` module holding exactly the recorded names: each
class is a ``unittest.mock.create_autospec(..., spec_set=True)`` of a class with the recorded
members, whose methods take the recorded parameters, so using a name that version lacks (or
calling a method with a wrong shape) raises, as the real bindings would. Enums are ``IntEnum``
with the recorded values. :class:`TrtWorld` wires the factories (builder -> network -> config,
runtime -> engine -> context) to strict instances, with an engine of edgeq's I/O shapes;
with ``onnx_engines=True`` (:class:`OnnxEngines`) engines are built from the parsed ONNX, keep
their optimisation profile and input shapes as TensorRT does, and execute on ONNX Runtime.

What this proves: that edgeq's and Polygraphy's calls exist with those call shapes in that
version, and with :class:`OnnxEngines` that edgeq keeps the profile and shape rules TensorRT
enforces. It proves nothing about TensorRT's numerics or anything else of its behaviour.
"""

from __future__ import annotations

import enum
import importlib.machinery
import inspect
import json
import keyword
import types
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple
from unittest import mock

SURFACES = Path(__file__).resolve().parent / "surfaces"
#: Classes user code subclasses (calibrators, logger, callbacks): real classes, not mocks.
SUBCLASSED = (
    "ILogger",
    "IInt8Calibrator",
    "IInt8EntropyCalibrator",
    "IInt8EntropyCalibrator2",
    "IInt8MinMaxCalibrator",
    "IInt8LegacyCalibrator",
    "IProfiler",
    "IProgressMonitor",
    "IAlgorithmSelector",
    "IGpuAllocator",
    "IErrorRecorder",
    "IOutputAllocator",
)


def versions() -> List[str]:
    return sorted(
        (p.stem for p in SURFACES.glob("*.json")), key=lambda v: tuple(int(x) for x in v.split("."))
    )


def load_surface(version: str) -> Dict[str, Any]:
    return json.loads((SURFACES / f"{version}.json").read_text())


def _stub(params: Any, method: bool = True) -> Any:
    """A function with the recorded parameters (``"*"``: any), for autospec's signature checks."""

    def f(*args: Any, **kwargs: Any) -> None:
        return None

    if params == "*" or not isinstance(params, list):
        return f
    ps = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)] if method else []
    for p in params:
        name, has_default = p.rstrip("="), p.endswith("=")
        if not name.isidentifier() or keyword.iskeyword(name):
            return f
        ps.append(
            inspect.Parameter(
                name,
                inspect.Parameter.POSITIONAL_OR_KEYWORD,
                default=None if has_default else inspect.Parameter.empty,
            )
        )
    try:
        f.__signature__ = inspect.Signature(ps)  # type: ignore[attr-defined]
    except ValueError:  # a defaulted parameter before a plain one: accept any call
        pass
    return f


class _Sentinel:
    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name


def _spec_class(name: str, entry: Dict[str, Any]) -> type:
    attrs: Dict[str, Any] = {}
    for m, kind in entry["members"].items():
        if m in ("__enter__", "__exit__", "__iter__", "__len__", "__getitem__", "__int__"):
            attrs[m] = _stub("*")
        elif kind == "property":
            attrs[m] = None
        elif kind == "attribute":
            attrs[m] = _Sentinel(f"{name}.{m}")
        else:
            attrs[m] = _stub(kind)
    if "__init__" not in attrs:
        attrs["__init__"] = _stub("*")
    return type(name, (), attrs)


class _StrictModule(types.ModuleType):
    """A module whose names are exactly a surface's; class mocks are made on first use (speed)."""

    def __init__(self, surface: Dict[str, Any]) -> None:
        super().__init__("tensorrt")
        self._surface = surface
        self._edgeq_specs: Dict[str, type] = {}  # for instance(); not a TensorRT name
        self.__version__ = surface["version"]
        self.__file__ = f"<strict mock of TensorRT {surface['version']}>"
        self.__spec__ = importlib.machinery.ModuleSpec("tensorrt", None)  # find_spec() sees it installed

    def __getattr__(self, name: str) -> Any:
        surface = self.__dict__.get("_surface")
        if surface is None:
            raise AttributeError(name)
        value: Any
        if name in surface["classes"]:
            entry = surface["classes"][name]
            if entry.get("enum"):
                value = enum.IntEnum(name, entry["enum"])
            elif name in SUBCLASSED:
                value = _spec_class(name, entry)
            else:
                self._edgeq_specs[name] = _spec_class(name, entry)
                value = mock.create_autospec(self._edgeq_specs[name], spec_set=True)
        elif name in surface["functions"]:
            value = mock.create_autospec(_stub(surface["functions"][name], method=False))
        elif name in surface.get("attributes", {}):  # float32 = DataType.FLOAT, aliases
            cls_name, _, member = surface["attributes"][name].partition(".")
            value = getattr(getattr(self, cls_name), member) if member else getattr(self, cls_name)
        else:
            raise AttributeError(
                f"module 'tensorrt' (strict mock of {surface['version']}) has no attribute '{name}'"
            )
        setattr(self, name, value)
        return value

    def __dir__(self) -> List[str]:
        s = self._surface
        return sorted(set(s["classes"]) | set(s["functions"]) | set(s.get("attributes", {})))


def strict_tensorrt(version: str) -> types.ModuleType:
    """A ``tensorrt`` module of exactly the recorded surface of ``version``."""
    return _StrictModule(load_surface(version))


def instance(trt: Any, cls_name: str) -> Any:
    """A fresh strict instance mock of ``trt.<cls_name>`` (AttributeError if the version lacks it)."""
    getattr(trt, cls_name)
    return mock.create_autospec(trt._edgeq_specs[cls_name], spec_set=True, instance=True)


class TrtWorld:
    """The strict mock module with its factories wired up for one edgeq model.

    ``layers`` are the network's layer types (``"QUANTIZE"`` marks a QDQ network); ``engine``
    describes the deserialised engine's I/O (name -> (shape, mode)).
    """

    def __init__(
        self,
        version: str,
        input_name: str = "heightmaps",
        output_name: str = "q",
        in_shape: Tuple[int, ...] = (16, 4, 160, 160),
        out_shape: Tuple[int, ...] = (16, 2, 20, 20),
        qdq: bool = False,
        dla_cores: int = 0,
        onnx_engines: bool = False,
    ) -> None:
        self.version = version
        self.trt = trt = strict_tensorrt(version)
        self.builder = instance(trt, "Builder")
        trt.Builder.return_value = self.builder
        self.network = instance(trt, "INetworkDefinition")
        self.builder.create_network.return_value = self.network
        self.config = instance(trt, "IBuilderConfig")
        self.builder.create_builder_config.return_value = self.config
        self.builder.num_DLA_cores = dla_cores
        self._stateful_config()
        self.profiles: List[Any] = []
        self.builder.create_optimization_profile.side_effect = self._profile
        self.builder.build_serialized_network.return_value = b"edgeq-mock-plan"
        self.config.create_timing_cache.return_value = instance(trt, "ITimingCache")
        self.parser = instance(trt, "OnnxParser")
        trt.OnnxParser.return_value = self.parser
        self.parser.parse.return_value = True
        self.parser.num_errors = 0
        tensor = instance(trt, "ITensor")
        tensor.name, tensor.shape, tensor.dtype = input_name, in_shape, trt.DataType.FLOAT
        tensor.is_shape_tensor = False
        out = instance(trt, "ITensor")
        out.name, out.shape, out.dtype = output_name, out_shape, trt.DataType.FLOAT
        out.is_shape_tensor = False
        self.network.num_inputs, self.network.num_outputs = 1, 1
        self.network.get_input.side_effect = lambda i: [tensor][i]
        self.network.get_output.side_effect = lambda i: [out][i]
        kinds = ["CONVOLUTION", "ACTIVATION"] + (["QUANTIZE", "DEQUANTIZE"] if qdq else [])
        self.layers = [self._layer(k) for k in kinds]
        if hasattr(self.network, "__iter__"):
            self.network.__iter__.side_effect = lambda: iter(self.layers)
        self.network.__getitem__.side_effect = lambda i: self.layers[i]  # iteration where no __iter__
        self.network.num_layers = len(self.layers)
        self.network.get_layer.side_effect = lambda i: self.layers[i]
        self.network.__len__.return_value = len(self.layers)
        self._engine(input_name, output_name, in_shape, out_shape)
        if onnx_engines:
            OnnxEngines(self)

    def _stateful_config(self) -> None:
        """The builder config keeps the flags and pools set on it, and has TensorRT's defaults."""
        trt, cfg = self.trt, self.config
        self.set_flags: List[Any] = []
        self.pools: Dict[Any, int] = {}
        self.added_profiles: List[Any] = []  # IOptimizationProfile mocks given to the config
        cfg.set_flag.side_effect = lambda f: self.set_flags.append(f) if f not in self.set_flags else None
        cfg.clear_flag.side_effect = lambda f: self.set_flags.remove(f) if f in self.set_flags else None
        cfg.get_flag.side_effect = lambda f: f in self.set_flags
        if hasattr(cfg, "set_memory_pool_limit"):  # a surface test may have taken it out
            cfg.set_memory_pool_limit.side_effect = lambda pool, n: self.pools.__setitem__(pool, n)
            cfg.get_memory_pool_limit.side_effect = lambda pool: self.pools.get(pool, 1 << 30)
        cfg.add_optimization_profile.side_effect = self._added_profile
        cfg.num_optimization_profiles = 0
        defaults = {
            "DLA_core": -1,
            "default_device_type": trt.DeviceType.GPU,
            "int8_calibrator": None,
            "engine_capability": list(trt.EngineCapability)[0],
            "profiling_verbosity": list(trt.ProfilingVerbosity)[0],
        }
        for name, value in defaults.items():
            if hasattr(cfg, name):
                setattr(cfg, name, value)
        for name, value in (
            ("get_tactic_sources", 0),
            ("get_preview_feature", False),
            ("get_quantization_flag", False),
        ):
            if hasattr(cfg, name):
                getattr(cfg, name).return_value = value

    def _added_profile(self, profile: Any) -> int:
        self.added_profiles.append(profile)
        self.config.num_optimization_profiles += 1
        return self.config.num_optimization_profiles - 1

    def _layer(self, kind: str) -> Any:
        layer = instance(self.trt, "ILayer")
        layer.type = getattr(self.trt.LayerType, kind)
        if hasattr(layer, "precision_is_set"):  # gone in 11 (strongly typed networks)
            layer.precision_is_set = False
        layer.name = kind.lower()
        return layer

    def _profile(self) -> Any:
        p = instance(self.trt, "IOptimizationProfile")
        self.profiles.append(p)
        return p

    def _engine(
        self, input_name: str, output_name: str, in_shape: Tuple[int, ...], out_shape: Tuple[int, ...]
    ) -> None:
        trt = self.trt
        self.runtime = instance(trt, "Runtime")
        trt.Runtime.return_value = self.runtime
        self.engine = instance(trt, "ICudaEngine")
        self.runtime.deserialize_cuda_engine.return_value = self.engine
        self.context = instance(trt, "IExecutionContext")
        self.engine.create_execution_context.return_value = self.context
        names = [input_name, output_name]
        shapes = {input_name: in_shape, output_name: out_shape}
        self.engine.num_io_tensors = 2
        self.engine.get_tensor_name.side_effect = lambda i: names[i]
        self.engine.get_tensor_dtype.side_effect = lambda n: trt.DataType.FLOAT
        self.engine.get_tensor_shape.side_effect = lambda n: shapes[n]
        self.engine.get_tensor_mode.side_effect = lambda n: (
            trt.TensorIOMode.INPUT if n == input_name else trt.TensorIOMode.OUTPUT
        )
        self.context.get_tensor_shape.side_effect = lambda n: shapes[n]
        for method in ("set_tensor_address", "set_input_shape", "execute_async_v3"):
            if hasattr(self.context, method):  # a surface test may have taken one out
                getattr(self.context, method).return_value = True

    def flags(self) -> List[str]:
        """The BuilderFlag names set on the config (and not cleared), in order."""
        return [f.name for f in self.set_flags]


Dims = Tuple[int, ...]


def _as_dims(shape: Any) -> Dims:
    return tuple(int(d) for d in shape)


def profile_shapes(profile: Any) -> Dict[str, Tuple[Dims, Dims, Dims]]:
    """name -> (min, opt, max) of what was set on an IOptimizationProfile mock (``set_shape``)."""
    out: Dict[str, Tuple[Dims, Dims, Dims]] = {}
    for c in profile.set_shape.call_args_list:
        args = list(c.args) + [c.kwargs[k] for k in ("input", "min", "opt", "max") if k in c.kwargs]
        name, lo, opt, hi = args
        out[str(name)] = (_as_dims(lo), _as_dims(opt), _as_dims(hi))
    return out


class OnnxEngines:
    """TensorRT's build and run as edgeq's code sees them, over ONNX Runtime
    (``TrtWorld(version, onnx_engines=True)``): the strict mocks keep checking every name and call
    shape; this gives them the behaviour real TensorRT has where edgeq depends on it.

    - ``OnnxParser.parse(model)`` reads the ONNX it is given (ONNX Runtime): the network's inputs
      and outputs are the graph's, ``-1`` on dynamic axes;
    - ``build_serialized_network`` checks the optimisation profiles as TensorRT does (a network
      with dynamic inputs needs a profile; each profile has every dynamic input, of the input's
      rank, its fixed dims unchanged, ``1 <= min <= opt <= max``) and returns None otherwise (a
      failed build); the plan remembers the ONNX and the profile;
    - a deserialised engine has the graph's I/O tensors (float32) and that profile
      (``get_tensor_profile_shape``); each execution context keeps its own input shapes and
      tensor addresses: ``set_input_shape`` returns False for an unknown input, a wrong rank or
      fixed dim, or a dim outside the profile; the output's shape is known once every input's
      is set (its dynamic axis = their common batch); ``execute_async_v3`` returns False unless
      every dynamic input's shape and every I/O tensor's address is set, and otherwise runs the
      ONNX in ONNX Runtime on the float32 bytes at the input addresses and writes the output at
      its address (what a strongly typed build parsed, the fp16 copy, is what runs).

    Not modelled: numerics of TensorRT's kernels, FP16 of a weakly typed build (the fp32 graph
    runs), several profiles per context, streams (execution is synchronous).
    """

    def __init__(self, world: TrtWorld) -> None:
        self.world = world
        self.trt = world.trt
        self.plans: Dict[bytes, Dict[str, Any]] = {}
        self.engines: List[Any] = []
        self.contexts: List[Any] = []
        self.executions: List[Dict[str, Dims]] = []  # the input shapes of every execution
        self._parsed: Optional[Tuple[bytes, List[Tuple[str, Dims]], List[Tuple[str, Dims]]]] = None
        self._seen = 0  # profiles of earlier builds (the config mock is one object)
        world.onnx = self
        world.parser.parse.side_effect = self._parse
        world.builder.build_serialized_network.side_effect = self._build
        world.runtime.deserialize_cuda_engine.side_effect = self._deserialise

    @staticmethod
    def _session(model: bytes) -> Any:
        import onnxruntime as ort

        return ort.InferenceSession(model, providers=["CPUExecutionProvider"])

    def _tensor(self, name: str, shape: Dims) -> Any:
        t = instance(self.trt, "ITensor")
        t.name, t.shape, t.dtype, t.is_shape_tensor = name, shape, self.trt.DataType.FLOAT, False
        return t

    def _parse(self, model: Any, path: Any = None) -> bool:
        model = bytes(model)
        sess = self._session(model)

        def dims(shape: Any) -> Dims:
            return tuple(d if isinstance(d, int) and d > 0 else -1 for d in shape)

        ins = [(i.name, dims(i.shape)) for i in sess.get_inputs()]
        outs = [(o.name, dims(o.shape)) for o in sess.get_outputs()]
        in_t = [self._tensor(n, s) for n, s in ins]
        out_t = [self._tensor(n, s) for n, s in outs]
        net = self.world.network
        net.num_inputs, net.num_outputs = len(ins), len(outs)
        net.get_input.side_effect = lambda i: in_t[i]
        net.get_output.side_effect = lambda i: out_t[i]
        self._parsed = (model, ins, outs)
        return True

    def _build(self, network: Any, config: Any) -> Optional[bytes]:
        assert self._parsed is not None, "build_serialized_network before OnnxParser.parse"
        model, ins, outs = self._parsed
        profiles = [profile_shapes(p) for p in self.world.added_profiles[self._seen :]]
        self._seen = len(self.world.added_profiles)
        if any(-1 in s for _, s in ins) and not profiles:
            return None  # "Network has dynamic or shape inputs, but no optimization profile"
        for prof in profiles:
            for name, shape in ins:
                entry = prof.get(name)
                if entry is None:
                    if -1 in shape:
                        return None  # the profile is missing values for a dynamic input
                    continue
                lo, opt, hi = entry
                if not len(lo) == len(opt) == len(hi) == len(shape):
                    return None
                for d, a, b, c in zip(shape, lo, opt, hi):
                    if not 1 <= a <= b <= c or (d != -1 and not a == b == c == d):
                        return None
        plan = b"edgeq-mock-plan:%d" % len(self.plans)
        self.plans[plan] = {
            "model": model,
            "inputs": ins,
            "outputs": outs,
            "profile": profiles[0] if profiles else {},
        }
        return plan

    def _deserialise(self, data: Any) -> Any:
        plan = self.plans.get(bytes(data))
        if plan is None:
            return None  # TensorRT: not a plan of this TensorRT
        trt = self.trt
        engine = instance(trt, "ICudaEngine")
        ins, outs, prof = dict(plan["inputs"]), dict(plan["outputs"]), plan["profile"]
        names = list(ins) + list(outs)
        shapes = dict(ins, **outs)
        engine.num_io_tensors = len(names)
        engine.num_optimization_profiles = 1
        engine.get_tensor_name.side_effect = lambda i: names[i]
        engine.get_tensor_dtype.side_effect = lambda n: trt.DataType.FLOAT
        engine.get_tensor_shape.side_effect = lambda n: shapes[n]
        engine.get_tensor_mode.side_effect = lambda n: (
            trt.TensorIOMode.INPUT if n in ins else trt.TensorIOMode.OUTPUT
        )

        def profile_shape(name: str, index: int) -> List[Dims]:
            if index != 0 or name not in ins:
                raise RuntimeError(f"no profile {index} shape of '{name}'")
            return list(prof.get(name, (ins[name],) * 3))

        engine.get_tensor_profile_shape.side_effect = profile_shape
        engine.create_execution_context.side_effect = lambda: self._context(plan)
        self.engines.append(engine)
        self.world.engine = engine
        return engine

    def _context(self, plan: Dict[str, Any]) -> Any:
        import ctypes

        import numpy as np

        ctx = instance(self.trt, "IExecutionContext")
        ins, outs, prof = dict(plan["inputs"]), dict(plan["outputs"]), plan["profile"]
        set_shapes: Dict[str, Dims] = {}
        addresses: Dict[str, int] = {}

        def set_input_shape(name: str, shape: Any) -> bool:
            shape = _as_dims(shape)
            want = ins.get(name)
            if want is None or len(shape) != len(want):
                return False
            if any(w != -1 and d != w for d, w in zip(shape, want)):
                return False
            lo, _, hi = prof.get(name, (want, want, want))
            if any(not a <= d <= c for d, a, c in zip(shape, lo, hi)):
                return False
            set_shapes[name] = shape
            return True

        def current(name: str) -> Dims:
            return set_shapes.get(name, ins[name])

        def get_tensor_shape(name: str) -> Dims:
            if name in ins:
                return current(name)
            now = [current(n) for n in ins]
            batches = {s[0] for s in now}
            if any(-1 in s for s in now) or len(batches) != 1:
                return outs[name]
            n = batches.pop()
            return tuple(n if d == -1 else d for d in outs[name])

        def set_tensor_address(name: str, ptr: int) -> bool:
            if name not in ins and name not in outs:
                return False
            addresses[name] = int(ptr)
            return True

        def execute(stream: Any) -> bool:
            now = {n: current(n) for n in ins}
            if any(-1 in s for s in now.values()) or set(addresses) != set(ins) | set(outs):
                return False
            feeds = {
                n: np.ctypeslib.as_array((ctypes.c_float * int(np.prod(s))).from_address(addresses[n]))
                .reshape(s)
                .copy()
                for n, s in now.items()
            }
            if "session" not in plan:
                plan["session"] = self._session(plan["model"])
            results = plan["session"].run(None, feeds)
            for name, y in zip(outs, results):
                want = get_tensor_shape(name)
                assert tuple(y.shape) == want, (
                    f"ONNX Runtime gave {y.shape} for '{name}', TensorRT says {want}"
                )
                dst = np.ctypeslib.as_array((ctypes.c_float * y.size).from_address(addresses[name]))
                dst[:] = np.asarray(y, dtype=np.float32).ravel()
            self.executions.append(now)
            return True

        ctx.set_input_shape.side_effect = set_input_shape
        ctx.get_tensor_shape.side_effect = get_tensor_shape
        ctx.set_tensor_address.side_effect = set_tensor_address
        ctx.execute_async_v3.side_effect = execute
        self.contexts.append(ctx)
        self.world.context = ctx
        return ctx


class FakeCudart:
    """The CUDA runtime functions edgeq calls, over host memory (a device stand-in for tests).

    ``cudaMalloc`` hands out numpy buffers by address; copies are real ``memmove``s, so data
    written "to the device" can be read back. Returns 0 (cudaSuccess) like libcudart.
    """

    def __init__(self, devices: int = 1, name: bytes = b"Fake GPU", cc: Tuple[int, int] = (8, 7)) -> None:
        import ctypes

        import numpy as np

        self._ctypes, self._np = ctypes, np
        self.devices, self.device_name, self.cc = devices, name, cc
        self.buffers: Dict[int, Any] = {}
        self.calls: List[str] = []
        self.streams = 0

    def cudaGetDeviceCount(self, ref: Any) -> int:  # noqa: N802 - the C name
        ref._obj.value = self.devices
        return 0 if self.devices else 100

    def cudaSetDevice(self, i: int) -> int:  # noqa: N802
        return 0

    def cudaGetDeviceProperties(self, buf: Any, i: int) -> int:  # noqa: N802
        self._ctypes.memmove(buf, self.device_name + b"\0", len(self.device_name) + 1)
        return 0

    def cudaDeviceGetAttribute(self, ref: Any, attr: int, i: int) -> int:  # noqa: N802
        ref._obj.value = self.cc[0] if attr == 75 else self.cc[1]
        return 0

    def cudaMalloc(self, ref: Any, n: int) -> int:  # noqa: N802
        arr = self._np.zeros(int(n), dtype=self._np.uint8)
        ptr = arr.ctypes.data
        self.buffers[ptr] = arr
        ref._obj.value = ptr
        return 0

    def cudaFree(self, ptr: int) -> int:  # noqa: N802
        self.calls.append("free")
        return 0 if self.buffers.pop(int(ptr), None) is not None else 1

    def cudaStreamCreate(self, ref: Any) -> int:  # noqa: N802
        self.streams += 1
        ref._obj.value = 0x5000 + self.streams
        return 0

    def cudaStreamDestroy(self, s: int) -> int:  # noqa: N802
        self.calls.append("destroy_stream")
        return 0

    def cudaMemcpyAsync(self, dst: int, src: int, n: int, kind: int, stream: Optional[int]) -> int:  # noqa: N802
        self._ctypes.memmove(dst, src, n)
        self.calls.append("h2d" if kind == 1 else "d2h")
        return 0

    def cudaStreamSynchronize(self, s: int) -> int:  # noqa: N802
        self.calls.append("sync")
        return 0
