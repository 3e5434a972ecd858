"""The edgeq metadata carried inside an exported ONNX model. Torch-free, Python 3.8 compatible.

Keys in ``ModelProto.metadata_props``:

- ``edgeq.spec``: the :class:`~edgeq.runtime.spec.ModelSpec` as JSON (required: without it a file is
  not an edgeq model);
- ``edgeq.info``: JSON with the rest: ``precision`` (``fp32`` | ``int8-qdq``), ``input_name``,
  ``output_name``, ``macs_per_image``, ``edgeq_version``, ``source_sha256`` (of the checkpoint),
  and for quantized files the calibration facts.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Tuple, Union

from ..errors import EdgeqError, first_line
from ..fileio import check_regular, is_utf8_name, read_regular, shown
from . import digest
from .bounds import MAX_JSON_BYTES, json_text
from .spec import ONNX_SPEC_KEY, ModelSpec, check_io

INFO_KEY = "edgeq.info"
INPUT_NAME = "heightmaps"
OUTPUT_NAME = "q"


#: the largest ONNX file read into memory (protobuf's own limit on one serialized message)
MAX_ONNX_BYTES = 2 << 30


def model_source(path: Union[str, Path], what: str = "model file") -> Union[str, bytes]:
    """What ONNX Runtime and OpenVINO are given to open the regular file ``path``
    (:func:`edgeq.fileio.check_regular`: a FIFO or a folder is one line saying what it is): its
    name when that is valid UTF-8, else the file's bytes. Linux names are bytes; both libraries
    take a path only as UTF-8 text, and both open a model from memory. A model whose weights lie
    in external data files is found only through its path: for such a name, one line."""
    check_regular(path, what)
    if is_utf8_name(path):
        return str(path)
    data = read_regular(path, shown(path), MAX_ONNX_BYTES)
    try:
        external = digest.external_tensors(digest.graph_bytes(data))
    except ValueError:  # not an ONNX file: the library says so
        external = []
    if external:
        raise EdgeqError(
            f"{what} {shown(path)}: its name is not valid UTF-8 and its weights lie in external data "
            "files, which the model libraries find only from a UTF-8 path; rename the file"
        )
    return data


def _session(path: Path, optimize: bool = False) -> Any:
    """An ONNX Runtime CPU session on ``path`` (unoptimised: cheapest to build); one-line errors."""
    source = model_source(path)  # a name ORT cannot take is read as bytes, not "not a loadable model"
    try:
        import onnxruntime as ort
    except ImportError:
        raise EdgeqError("onnxruntime is not installed; install it with: pip install onnxruntime") from None
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3  # errors only: ORT's warnings are not ours to print
    try:
        return ort.InferenceSession(source, so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types (Fail, InvalidGraph, ...)
        raise EdgeqError(f"'{path}' is not a loadable ONNX model: {first_line(e)}") from None


def read_metadata_map(path: Union[str, Path]) -> Dict[str, str]:
    """``metadata_props`` of an ONNX file, read with onnxruntime (no onnx package needed)."""
    return _metadata(_session(Path(path)), Path(path))


def _metadata(sess: Any, path: Path) -> Dict[str, str]:
    """The session's metadata map; bytes that are not UTF-8 are one line naming the file."""
    try:
        return dict(sess.get_modelmeta().custom_metadata_map)
    except UnicodeDecodeError as e:
        raise EdgeqError(
            f"'{path}': its metadata is not UTF-8 text ({e.reason} at byte {e.start}); "
            "expected the UTF-8 JSON edgeq export writes"
        ) from None


def parse_metadata(props: Dict[str, str], where: str = "model") -> Tuple[ModelSpec, Dict[str, Any]]:
    if ONNX_SPEC_KEY not in props:
        raise EdgeqError(
            f"{where} carries no edgeq spec (metadata key '{ONNX_SPEC_KEY}'); export it with "
            "'edgeq export CKPT'"
        )
    spec_dict = json_text(props[ONNX_SPEC_KEY], f"{where}: metadata '{ONNX_SPEC_KEY}'", MAX_JSON_BYTES)
    spec = ModelSpec.from_dict(spec_dict)
    info = json_text(props.get(INFO_KEY, "{}"), f"{where}: metadata '{INFO_KEY}'", MAX_JSON_BYTES)
    if not isinstance(info, dict):
        raise EdgeqError(
            f"{where}: metadata '{INFO_KEY}' is a JSON {type(info).__name__}; expected an object"
        )
    for key in ("precision", "input_name", "output_name"):
        if key in info and not isinstance(info[key], str):
            raise EdgeqError(f"{where}: '{INFO_KEY}' field {key} is {info[key]!r}; expected a string")
    return spec, info


def check_graph(sess: Any, spec: ModelSpec, info: Dict[str, Any], where: str) -> None:
    """The graph's input/output against the spec (:func:`~edgeq.runtime.spec.check_io`); where
    dims are dynamic, one probe run on a batch of 1 (or the static batch) settles it."""
    import numpy as np

    ins = [(i.name, i.shape) for i in sess.get_inputs()]
    outs = [(o.name, o.shape) for o in sess.get_outputs()]
    if check_io(spec, ins, outs, str(info.get("input_name", INPUT_NAME)), where):
        return
    dim0 = ins[0][1][0] if ins[0][1] else None
    n = dim0 if isinstance(dim0, int) and dim0 > 0 else 1
    x = np.zeros((n, 4, spec.input_size, spec.input_size), dtype=np.float32)
    try:
        y = sess.run(None, {ins[0][0]: x})[0]
    except Exception as e:  # ORT's own exception types
        raise EdgeqError(
            f"{where}: a probe run on a {x.shape} batch (its spec's input) fails: {first_line(e)}"
        ) from None
    want = (n, 2, spec.output_size, spec.output_size)
    if tuple(y.shape) != want:
        raise EdgeqError(
            f"{where}: a probe run on a {x.shape} batch returns {tuple(y.shape)}; its spec needs {want}"
        )


def read_spec(path: Union[str, Path]) -> Tuple[ModelSpec, Dict[str, Any]]:
    """(spec, info) of an edgeq ONNX file, its graph checked against the spec and its weight
    digest verified (:mod:`~edgeq.runtime.digest`); one-line error otherwise."""
    path = Path(path)
    sess = _session(path)
    props = _metadata(sess, path)
    spec, info = parse_metadata(props, f"'{path}'")
    check_graph(sess, spec, info, f"'{path}'")
    digest.verify(path, props)
    return spec, info


def metadata_props(spec: ModelSpec, info: Dict[str, Any]) -> Dict[str, str]:
    """The key/value strings to store in an ONNX model for ``spec`` and ``info``."""
    return {ONNX_SPEC_KEY: spec.to_json(), INFO_KEY: json.dumps(info, sort_keys=True)}
