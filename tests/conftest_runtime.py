"""Helpers for the runtime and backend tests: tiny networks, ONNX files, and VPG's torch step.

``vpg_reference_q`` is an independent torch transcription of one VPG decision step (the
conventions the numpy runtime must reproduce): pad with zeros, normalise, resample, rotate with
``F.affine_grid`` / ``F.grid_sample(nearest)`` and VPG's matrices, run the net, rotate back,
upsample bilinearly by P/20, crop. ``align_corners=True`` is VPG's PyTorch 0.3 behaviour.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from edgeq.onnx_meta import INPUT_NAME, OUTPUT_NAME, metadata_props
from edgeq.spec import ModelSpec


class TinyQNet(nn.Module):
    """(N, 4, R, R) -> (N, 2, 20, 20) with a few thousand parameters (R = 20 * 2**n)."""

    def __init__(self, input_size: int = 160, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        layers: List[nn.Module] = []
        c, size = 4, input_size
        while size > 20:
            layers += [nn.Conv2d(c, 8, 3, stride=2, padding=1), nn.ReLU()]
            c, size = 8, size // 2
        layers += [nn.Conv2d(c, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 2, 1)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def export_onnx(model: nn.Module, spec: ModelSpec, path: Path, info: Dict[str, Any] = None) -> Path:
    """Export ``model`` to ONNX with edgeq's metadata (stand-in until edgeq.export lands)."""
    import onnx

    model = model.eval()
    x = torch.zeros(spec.num_rotations, 4, spec.input_size, spec.input_size)
    torch.onnx.export(model, (x,), str(path), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                      opset_version=17, dynamo=False)
    proto = onnx.load(str(path))
    meta = {"precision": "fp32", "input_name": INPUT_NAME, "output_name": OUTPUT_NAME}
    meta.update(info or {})
    for k, v in metadata_props(spec, meta).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(path))
    return path


def quantize_qdq(fp32_path: Path, out_path: Path, spec: ModelSpec, scenes: List[Tuple[np.ndarray, np.ndarray]]) -> Path:
    """A QDQ INT8 copy of ``fp32_path`` calibrated on ``scenes`` (ONNX Runtime's quantizer)."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from edgeq.preprocess import Preprocessor

    pre = Preprocessor(spec)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter([{INPUT_NAME: pre(c, d)} for c, d in scenes])

        def get_next(self):  # type: ignore[no-untyped-def]
            return next(self.it, None)

    quantize_static(str(fp32_path), str(out_path), Reader(), quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)
    proto = onnx.load(str(out_path))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            e.value = e.value.replace('"precision": "fp32"', '"precision": "int8-qdq"')
    onnx.save(proto, str(out_path))
    return out_path


def _rotate(x: torch.Tensor, mat: List[List[float]]) -> torch.Tensor:
    theta = torch.tensor([mat], dtype=torch.float32).expand(x.shape[0], 2, 3)
    grid = F.affine_grid(theta, list(x.shape), align_corners=True)
    return F.grid_sample(x, grid, mode="nearest", padding_mode="zeros", align_corners=True)


def vpg_reference_batch(spec: ModelSpec, color: np.ndarray, depth: np.ndarray) -> torch.Tensor:
    """VPG's (K, 4, R, R) network input, built with torch ops."""
    h, w = spec.heightmap_size
    P, R = spec.pad_size, spec.input_size
    top, left = (P - h) // 2, (P - w) // 2
    raw = torch.zeros(1, 4, P, P, dtype=torch.float64)
    raw[0, :3, top : top + h, left : left + w] = torch.from_numpy(color.astype(np.float64)).permute(2, 0, 1)
    raw[0, 3, top : top + h, left : left + w] = torch.from_numpy(np.nan_to_num(depth).astype(np.float64))
    mean = torch.tensor(spec.color_mean, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(spec.color_std, dtype=torch.float64).view(1, 3, 1, 1)
    x = torch.cat([(raw[:, :3] / 255.0 - mean) / std, (raw[:, 3:] - spec.depth_mean) / spec.depth_std], dim=1)
    if R > P:  # VPG: scipy zoom(order=0) x2
        x = F.interpolate(x, size=(R, R), mode="nearest")
    elif R < P:
        x = F.avg_pool2d(x, P // R)
    x = x.float()
    rots = []
    for k in range(spec.num_rotations):
        t = k * 2 * math.pi / spec.num_rotations
        rots.append(_rotate(x, [[math.cos(-t), math.sin(-t), 0.0], [-math.sin(-t), math.cos(-t), 0.0]]))
    return torch.cat(rots, dim=0)


def vpg_reference_q_from_output(spec: ModelSpec, out: torch.Tensor) -> np.ndarray:
    """(K, 2, 20, 20) network output -> (2, K, H, W) Q maps, VPG's way."""
    h, w = spec.heightmap_size
    P = spec.pad_size
    top, left = (P - h) // 2, (P - w) // 2
    maps = []
    for k in range(spec.num_rotations):
        t = k * 2 * math.pi / spec.num_rotations
        back = _rotate(out[k : k + 1].float(), [[math.cos(t), math.sin(t), 0.0], [-math.sin(t), math.cos(t), 0.0]])
        up = F.interpolate(back, scale_factor=P / spec.output_size, mode="bilinear", align_corners=True)
        maps.append(up[0, :, top : top + h, left : left + w])
    return torch.stack(maps, dim=1).numpy()


def vpg_reference_q(model: nn.Module, spec: ModelSpec, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(2, K, H, W) Q maps of one heightmap by VPG's torch step."""
    with torch.no_grad():
        out = model.eval()(vpg_reference_batch(spec, color, depth))
    return vpg_reference_q_from_output(spec, out)


def argmax_key(q: np.ndarray) -> Tuple[int, int, int, int]:
    return tuple(int(v) for v in np.unravel_index(int(np.argmax(q)), q.shape))  # type: ignore[return-value]
