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
from .spec import ONNX_SPEC_KEY, ModelSpec

INFO_KEY = "edgeq.info"
INPUT_NAME = "heightmaps"
OUTPUT_NAME = "q"


def read_metadata_map(path: Union[str, Path]) -> Dict[str, str]:
    """``metadata_props`` of an ONNX file, read with onnxruntime (no onnx package needed)."""
    path = Path(path)
    if not path.is_file():
        raise EdgeqError(f"model file '{path}' does not exist")
    try:
        import onnxruntime as ort
    except ImportError:
        raise EdgeqError("onnxruntime is not installed; install it with: pip install onnxruntime") from None
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    try:
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types (Fail, InvalidGraph, ...)
        raise EdgeqError(f"'{path}' is not a loadable ONNX model: {first_line(e)}") from None
    return dict(sess.get_modelmeta().custom_metadata_map)


def parse_metadata(props: Dict[str, str], where: str = "model") -> Tuple[ModelSpec, Dict[str, Any]]:
    if ONNX_SPEC_KEY not in props:
        raise EdgeqError(
            f"{where} carries no edgeq spec (metadata key '{ONNX_SPEC_KEY}'); export it with 'edgeq export CKPT'"
        )
    spec = ModelSpec.from_json(props[ONNX_SPEC_KEY])
    try:
        info = json.loads(props.get(INFO_KEY, "{}"))
    except ValueError as e:
        raise EdgeqError(f"{where}: metadata '{INFO_KEY}' is not valid JSON: {e}") from None
    return spec, info


def read_spec(path: Union[str, Path]) -> Tuple[ModelSpec, Dict[str, Any]]:
    """(spec, info) of an edgeq ONNX file; one-line error if it has none."""
    return parse_metadata(read_metadata_map(path), f"'{path}'")


def metadata_props(spec: ModelSpec, info: Dict[str, Any]) -> Dict[str, str]:
    """The key/value strings to store in an ONNX model for ``spec`` and ``info``."""
    return {ONNX_SPEC_KEY: spec.to_json(), INFO_KEY: json.dumps(info, sort_keys=True)}
