"""``edgeq bench --peers``: what a user gets without edgeq, beside edgeq and the machine's limit.

One run, interleaved like any other: torch fp32 eager on the batch (what a user writes without
edgeq), torch bf16 (the ``torch-bf16`` backend: autocast, AMX where the CPU has it), on a CPU with
bf16 units OpenVINO at its own default there (``openvino-bf16``: float layers at bf16, so a user
sees what that default costs in decisions, the ``agree`` column), ONNX Runtime fp32, VPG's
per-rotation loop (one step: it takes seconds), the edgeq INT8 backends, and the int8 convolution
peak of :mod:`edgeq.bench.peak`. Headline ratios: best edgeq step vs torch fp32 step, vs the VPG
loop, and the best INT8 step's MAC/s as a share of the int8 peak.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

from .run import BenchReport, BenchRow

PEERS = ("torch", "torch-bf16", "ort-fp32", "vpg-loop@vpg")
#: the peer that runs only on a CPU with bf16 units (avx512_bf16, amx_bf16), after torch-bf16
BF16_PEER = "openvino-bf16"
EDGEQ_INT8 = ("openvino", "ort-int8")


def peer_backends(extra: str = "", bf16: Optional[bool] = None) -> str:
    """The --peers backend list: the peers (``openvino-bf16`` too where ``bf16``, by default where
    this CPU has bf16 units), then ``extra`` entries or else edgeq's INT8 backends."""
    if bf16 is None:
        from ..runtime.backends.openvino_backend import bf16_units

        bf16 = bf16_units() is not None
    peers = list(PEERS)
    if bf16:
        peers.insert(peers.index("torch-bf16") + 1, BF16_PEER)
    given = [x.strip() for x in extra.split(",") if x.strip()]
    names = peers + (given or list(EDGEQ_INT8))
    seen: List[str] = []
    for n in names:
        if n not in seen:
            seen.append(n)
    return ",".join(seen)


def _best(rows: List[BenchRow], pred: Any) -> Optional[BenchRow]:
    cand = [r for r in rows if pred(r)]
    return min(cand, key=lambda r: r.median_ms) if cand else None


def headline(report: BenchReport, peak: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """Best edgeq step vs torch fp32 and vs the VPG loop, and the share of the int8 peak."""
    rows = report.rows
    best = _best(rows, lambda r: r.backend in EDGEQ_INT8 or r.backend.startswith("trt"))
    torch32 = _best(rows, lambda r: r.backend == "torch")
    vpg = _best(rows, lambda r: r.backend == "vpg-loop")
    out: Dict[str, Any] = {"best": best.entry if best else None}
    if best is not None:
        out["best_median_ms"] = best.median_ms
        out["best_step_per_network"] = best.step_per_network
        if torch32 is not None:
            out["vs_torch_fp32"] = torch32.median_ms / best.median_ms
        if vpg is not None:
            out["vs_vpg_loop"] = vpg.median_ms / best.median_ms
        if peak is not None and best.step_gmacs_per_s:
            out["int8_peak_gmacs_per_s"] = peak["gmacs_per_s"]
            out["share_of_int8_peak_step"] = best.step_gmacs_per_s / peak["gmacs_per_s"]
            out["share_of_int8_peak_network"] = (best.gmacs_per_s or 0.0) / peak["gmacs_per_s"]
    return out
