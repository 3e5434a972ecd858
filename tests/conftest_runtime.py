"""Helpers for the runtime and backend tests: tiny networks, ONNX files, and VPG's torch step.

``vpg_reference_q`` is an independent torch transcription of one VPG decision step (the
conventions the numpy runtime must reproduce): pad with zeros, normalise, resample, rotate with
``F.affine_grid`` / ``F.grid_sample(nearest)`` and VPG's matrices, run the net, rotate back,
upsample bilinearly by P/20, crop. ``align_corners=True`` is VPG's PyTorch 0.3 behaviour.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from edgeq.data.synth import render_scene
from edgeq.models import default_spec
from edgeq.runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, metadata_props
from edgeq.runtime.spec import ModelSpec


# -- realistic heightmaps: the library's synthetic tabletops plus 0.5 mm sensor noise -------------
def tabletop_scene(
    spec: ModelSpec, rng: np.random.Generator, max_blocks: int = 12
) -> Tuple[np.ndarray, np.ndarray]:
    """One (color uint8 (H,W,3), depth float32 (H,W)) heightmap of a random block scene.

    The scene is :func:`edgeq.data.synth.render_scene` (the simulator's blocks and colours); the
    noise on the blocks is the tests' own: like a real depth camera, it breaks the exact ties of
    flat block tops, so "the same action as VPG's torch step" is decided by the conventions under
    test rather than by which of two equal pixels each library's argmax meets first.
    """
    n = int(rng.integers(1, max_blocks + 1))
    color, depth = render_scene(rng, n, spec.heightmap_size, spec.resolution, spec.workspace)
    noisy = depth + rng.normal(0.0, 0.0005, size=depth.shape) * (depth > 0)
    return color, np.clip(noisy, 0.0, None).astype(np.float32)


def tabletop_scenes(spec: ModelSpec, n: int, seed: int = 0) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``n`` scenes, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    return [tabletop_scene(spec, rng) for _ in range(n)]


class TinyQNet(nn.Module):
    """(N, 4, R, R) -> (N, 2, 20, 20) with a few thousand parameters (R = 20 * 2**n).

    Random convolutions plus a term rising with the pooled depth, so that, like a trained
    policy, its best actions lie on the blocks rather than on the flat empty table (where the
    upsampled maps have exact ties and any pixel of the plateau is an argmax).
    """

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
        self.pool = input_size // 20
        self.register_buffer("depth_gain", torch.tensor([0.5, 0.7]).view(1, 2, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x) + self.depth_gain * F.avg_pool2d(x[:, 3:4], self.pool)


def zoo_net(arch: str, seed: int) -> nn.Module:
    """A zoo network with random weights and non-trivial BatchNorm statistics, in eval mode."""
    from edgeq.models import create_model

    torch.manual_seed(seed)
    model = create_model(arch)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    return model.eval()


def export_onnx(model: nn.Module, spec: ModelSpec, path: Path, info: Dict[str, Any] = None) -> Path:
    """Export ``model`` to ONNX with edgeq's metadata (stand-in until edgeq.export lands)."""
    import onnx

    model = model.eval()
    x = torch.zeros(spec.num_rotations, 4, spec.input_size, spec.input_size)
    with warnings.catch_warnings():  # the TorchScript exporter announces its deprecation
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (x,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=17,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    meta = {"precision": "fp32", "input_name": INPUT_NAME, "output_name": OUTPUT_NAME}
    meta.update(info or {})
    for k, v in metadata_props(spec, meta).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(path))
    return path


def quantize_qdq(
    fp32_path: Path, out_path: Path, spec: ModelSpec, scenes: List[Tuple[np.ndarray, np.ndarray]]
) -> Path:
    """A QDQ INT8 copy of ``fp32_path`` calibrated on ``scenes`` (ONNX Runtime's quantizer)."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from edgeq.runtime.preprocess import Preprocessor

    pre = Preprocessor(spec)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter([{INPUT_NAME: pre(c, d)} for c, d in scenes])

        def get_next(self):  # type: ignore[no-untyped-def]
            return next(self.it, None)

    quantize_static(
        str(fp32_path),
        str(out_path),
        Reader(),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
    )
    proto = onnx.load(str(out_path))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            e.value = e.value.replace('"precision": "fp32"', '"precision": "int8-qdq"')
    onnx.save(proto, str(out_path))
    return out_path


def _rotate(x: torch.Tensor, mats: List[List[List[float]]]) -> torch.Tensor:
    """grid_sample(nearest, zeros) of each image of ``x`` with its own 2x3 matrix."""
    theta = torch.tensor(mats, dtype=x.dtype)
    grid = F.affine_grid(theta, [len(mats)] + list(x.shape[1:]), align_corners=True)
    return F.grid_sample(x, grid, mode="nearest", padding_mode="zeros", align_corners=True)


def _angles(spec: ModelSpec) -> List[float]:
    return [k * 2 * math.pi / spec.num_rotations for k in range(spec.num_rotations)]


def vpg_reference_batch(spec: ModelSpec, color: np.ndarray, depth: np.ndarray) -> torch.Tensor:
    """VPG's (K, 4, R, R) network input, built with torch ops."""
    h, w = spec.heightmap_size
    P, R = spec.pad_size, spec.input_size
    top, left = (P - h) // 2, (P - w) // 2
    raw = np.zeros((4, P, P), dtype=np.float64)  # VPG pads the raw heightmaps with zeros
    raw[:3, top : top + h, left : left + w] = color.transpose(2, 0, 1)
    raw[3, top : top + h, left : left + w] = np.nan_to_num(depth)
    mean = np.array(spec.color_mean).reshape(3, 1, 1)
    std = np.array(spec.color_std).reshape(3, 1, 1)
    raw[:3] = (raw[:3] / 255.0 - mean) / std
    raw[3] = (raw[3] - spec.depth_mean) / spec.depth_std
    x = torch.from_numpy(raw[None])
    if R > P:  # VPG: scipy zoom(order=0) x2
        x = F.interpolate(x, size=(R, R), mode="nearest")
    elif R < P:
        x = F.avg_pool2d(x, P // R)
    x = x.float().expand(spec.num_rotations, -1, -1, -1)
    mats = [[[math.cos(-t), math.sin(-t), 0.0], [-math.sin(-t), math.cos(-t), 0.0]] for t in _angles(spec)]
    return _rotate(x, mats)


def vpg_reference_q_from_output(spec: ModelSpec, out: torch.Tensor) -> np.ndarray:
    """(K, 2, 20, 20) network output -> (2, K, H, W) Q maps, VPG's way (float64 stays float64)."""
    h, w = spec.heightmap_size
    P = spec.pad_size
    top, left = (P - h) // 2, (P - w) // 2
    mats = [[[math.cos(t), math.sin(t), 0.0], [-math.sin(t), math.cos(t), 0.0]] for t in _angles(spec)]
    back = _rotate(out if out.dtype == torch.float64 else out.float(), mats)
    up = F.interpolate(back, scale_factor=P / spec.output_size, mode="bilinear", align_corners=True)
    return up[:, :, top : top + h, left : left + w].permute(1, 0, 2, 3).numpy()


def vpg_reference_q(model: nn.Module, spec: ModelSpec, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(2, K, H, W) Q maps of one heightmap by VPG's torch step."""
    with torch.no_grad():
        out = model.eval()(vpg_reference_batch(spec, color, depth))
    return vpg_reference_q_from_output(spec, out)


def argmax_key(q: np.ndarray) -> Tuple[int, int, int, int]:
    return tuple(int(v) for v in np.unravel_index(int(np.argmax(q)), q.shape))  # type: ignore[return-value]


# -- fixtures (imported by tests/runtime/conftest.py and tests/backends/conftest.py) --------------
@pytest.fixture(scope="session")
def spec() -> ModelSpec:
    return default_spec("fcn-160-4l")


@pytest.fixture(scope="session")
def tiny(spec: ModelSpec) -> TinyQNet:
    return TinyQNet(spec.input_size, seed=1).eval()


@pytest.fixture(scope="session")
def scenes(spec: ModelSpec) -> List[Tuple[np.ndarray, np.ndarray]]:
    return tabletop_scenes(spec, 50, seed=7)


@pytest.fixture(scope="session")
def onnx_path(tmp_path_factory: pytest.TempPathFactory, tiny: TinyQNet, spec: ModelSpec) -> Path:
    return export_onnx(tiny, spec, tmp_path_factory.mktemp("onnx") / "tiny.onnx")


@pytest.fixture(scope="session")
def int8_path(tmp_path_factory: pytest.TempPathFactory, onnx_path: Path, spec: ModelSpec, scenes) -> Path:  # type: ignore[no-untyped-def]
    return quantize_qdq(onnx_path, tmp_path_factory.mktemp("onnx") / "tiny.int8.onnx", spec, scenes[:8])
