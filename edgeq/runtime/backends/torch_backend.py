"""PyTorch backends: ``torch`` (the eager fp32 reference, one batched call), ``torch-bf16`` and ``vpg-loop``.

``vpg-loop`` runs the same network as VPG does today: one batch-1 forward pass per rotation,
16 in a row, fp32 eager (VPG's trainer loops over rotations and calls the net on each). It
exists so ``edgeq bench`` can measure what batching and quantization buy. Both load an edgeq
checkpoint (``.pt``) or VPG snapshot that :func:`edgeq.runtime.backends.open_backend` read through the
toolchain's :mod:`edgeq.models.checkpoint` (``weights_only=True``) and hands in as ``loaded``, or an
in-memory module (``loaded=module``, see ``Runtime.from_module``). torch is imported when the
backend is built, never when this module is imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError
from ..spec import ModelSpec
from .base import Backend, Feeds


class TorchBackend(Backend):
    """Eager PyTorch fp32 on the CPU (or ``device=...``), the whole batch in one call."""

    OPTIONS: Tuple[str, ...] = ("device",)

    name = "torch"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        torch = self._require("torch")
        self._torch = torch
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.device = torch.device(str(self.options.get("device", "cpu")))
        module = self.loaded
        if module is None:
            raise EdgeqError(
                f"{self.name}: no model was handed in for '{self.model_path.name}' "
                "(build it with edgeq.runtime.backends.open_backend, which reads the checkpoint)"
            )
        if hasattr(module, "build_model"):  # a checkpoint read by the toolchain (edgeq.models.checkpoint)
            module = module.build_model(eval_mode=True)
        self.model = module.eval().to(self.device)
        self.precision = "fp32"
        self.compute = "f32"

    def _forward(self, x: Any) -> Any:
        return self.model(x)

    def _infer_impl(self, feeds: Feeds) -> Dict[str, np.ndarray]:
        torch = self._torch
        with torch.inference_mode():
            x = torch.from_numpy(feeds[self.input_name]).to(self.device)
            y = self._forward(x)
            return {self.output_name: y.float().cpu().numpy()}

    def facts(self) -> Dict[str, Any]:
        return dict(super().facts(), device=self.device.type)

    @classmethod
    def float_precision(cls) -> Optional[str]:
        return "f32"

    def close(self) -> None:
        self.model = None

    def _describe_impl(self) -> str:
        threads = self.threads or self._torch.get_num_threads()
        return f"{self.name} (PyTorch eager {self.device.type}, fp32, {threads} threads)"


class TorchBF16Backend(TorchBackend):
    """The same batched call under bf16 autocast (CPU: AMX where present): what torch alone gets
    from lower precision, a peer in ``edgeq bench --peers``."""

    name = "torch-bf16"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        self.compute = "bf16"

    @classmethod
    def float_precision(cls) -> Optional[str]:
        return "bf16"

    def _forward(self, x: Any) -> Any:
        torch = self._torch
        with torch.autocast(self.device.type, dtype=torch.bfloat16):
            return self.model(x).float()

    def _describe_impl(self) -> str:
        threads = self.threads or self._torch.get_num_threads()
        return f"{self.name} (PyTorch eager {self.device.type}, bf16 autocast, {threads} threads)"


class VPGLoopBackend(TorchBackend):
    """VPG's way: one batch-1 forward pass per rotation, in sequence."""

    name = "vpg-loop"

    def _forward(self, x: Any) -> Any:
        return self._torch.cat([self.model(x[k : k + 1]) for k in range(x.shape[0])], dim=0)
