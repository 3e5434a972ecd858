"""The edgeq checkpoint: one ``.pt`` with architecture, spec, weights and training metadata.

Layout (a plain dict, so ``torch.load(weights_only=True)`` reads it without running code)::

    {"format": "edgeq-checkpoint", "version": 1, "arch": "fcn-160-4l",
     "spec": {...ModelSpec.to_dict()...}, "state_dict": {...}, "meta": {...}}

Checkpoints are untrusted files: they are only ever read with ``weights_only=True``, so a
pickle payload (``__reduce__``) is refused before any of it runs; whatever else torch's restricted
unpickler raises on a corrupt file (IndexError, KeyError, ...) becomes one line. A bare VPG
snapshot (a state dict with VPG's keys) is recognised and loads as the ``vpg`` architecture.

Integrity: ``save`` stores ``weights_sha256``, the SHA-256 of the arch, the spec and every tensor
(name, dtype, shape, bytes); ``load`` recomputes it and refuses a file that differs (a flipped
byte). A file without one (a VPG snapshot, a checkpoint saved before digests) is accepted with a
notice on the ``edgeq`` logger and ``Checkpoint.verified = False``.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Union

import torch
from torch import nn

from .. import providers
from ..errors import EdgeqError, first_line
from ..fileio import atomic_path
from ..runtime.spec import ModelSpec
from . import create_model, default_spec, model_info
from .vpg import looks_like_vpg_state_dict, upgrade_vpg_state_dict

FORMAT = "edgeq-checkpoint"
VERSION = 1
DIGEST_KEY = "weights_sha256"
_log = logging.getLogger("edgeq")


def weights_digest(arch: str, spec: Dict[str, Any], state: Dict[str, torch.Tensor]) -> str:
    """SHA-256 of the arch, the spec (canonical JSON) and every tensor (name, dtype, shape, bytes)."""
    h = hashlib.sha256()
    h.update(json.dumps({"arch": arch, "spec": spec}, sort_keys=True).encode())
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"\n{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def check_spec_fits(spec: ModelSpec, arch: str, input_size: int, where: str) -> None:
    """The spec describes the architecture: same name and input size (else a one-line error)."""
    if spec.arch != arch or spec.input_size != input_size:
        raise EdgeqError(
            f"{where}: spec (arch {spec.arch}, input_size {spec.input_size}) does not match architecture "
            f"'{arch}' (input {input_size}); the spec must describe the weights it travels with"
        )


@dataclass
class Checkpoint:
    arch: str
    spec: ModelSpec
    state_dict: Dict[str, torch.Tensor]
    meta: Dict[str, Any] = field(default_factory=dict)
    path: Optional[Path] = None
    sha256: str = ""  # of the whole file
    verified: bool = False  # its weights_sha256 was present and matched

    def build_model(self, eval_mode: bool = True) -> nn.Module:
        """The zoo model with these weights (strict load), in eval mode by default."""
        model = create_model(self.arch)
        try:
            model.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as e:
            detail = first_line(e, limit=300, lines=3)
            raise EdgeqError(
                f"{self.path or 'checkpoint'}: weights do not fit '{self.arch}': {detail}"
            ) from None
        return model.eval() if eval_mode else model


def save(
    path: Union[str, Path],
    model: nn.Module,
    arch: str,
    spec: Optional[ModelSpec] = None,
    meta: Optional[Dict[str, Any]] = None,
) -> Path:
    """Write ``model``'s weights with its arch and spec to ``path`` (atomically)."""
    info = model_info(arch)
    spec = spec or default_spec(info.name)
    check_spec_fits(spec, info.name, info.input_size, "the model")
    if spec.arch != info.name or spec.input_size != info.input_size:
        raise EdgeqError(
            f"spec (arch {spec.arch}, input {spec.input_size}) does not match model "
            f"'{info.name}' (input {info.input_size})"
        )
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "arch": info.name,
        "spec": spec.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": _plain(meta or {}),
    }
    payload[DIGEST_KEY] = weights_digest(info.name, payload["spec"], payload["state_dict"])
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def _plain(obj: Any) -> Any:
    """Metadata restricted to JSON-like values (weights_only loading accepts nothing else)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def load(path: Union[str, Path]) -> Checkpoint:
    """Read an edgeq checkpoint or a bare VPG snapshot; never executes code from the file."""
    path = Path(path)
    if not path.is_file():
        raise EdgeqError(f"checkpoint '{path}' does not exist or is not a file")
    raw = path.read_bytes()
    try:
        obj = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        m = re.search(r"GLOBAL ([\w.]+)", text)
        if m or "Unsupported global" in text:
            what = f" ({m.group(1)})" if m else ""
            raise EdgeqError(
                f"refusing '{path}': it contains pickled code or objects{what}, which edgeq never runs"
            ) from None
        raise EdgeqError(f"'{path}' is not a readable checkpoint (truncated or not a torch file)") from None
    except MemoryError:
        raise EdgeqError(
            f"'{path}' is not a readable checkpoint: it asks for more memory than there is"
        ) from None
    except Exception as e:  # torch's restricted unpickler on garbage: IndexError, KeyError, TypeError, ...
        raise EdgeqError(
            f"'{path}' is not a readable checkpoint (corrupt, truncated or not a torch file): "
            f"{first_line(e, limit=160)}"
        ) from None
    digest = hashlib.sha256(raw).hexdigest()
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        return _from_payload(obj, path, digest)
    vpg = obj if looks_like_vpg_state_dict(obj) else None
    if (
        vpg is None
        and isinstance(obj, dict)
        and "state_dict" in obj
        and looks_like_vpg_state_dict(obj["state_dict"])
    ):
        vpg = obj["state_dict"]
    if vpg is not None:
        if not all(isinstance(v, torch.Tensor) for v in vpg.values()):
            raise EdgeqError(f"'{path}': VPG snapshot holds non-tensor values; not a usable state dict")
        _log.warning(
            f"note: '{path}' is a VPG snapshot: it carries no weight digest, loaded without an "
            "integrity check"
        )
        state = upgrade_vpg_state_dict(vpg)
        return Checkpoint("vpg", default_spec("vpg"), dict(state), {"source": "vpg-snapshot"}, path, digest)
    bare = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if isinstance(bare, dict) and bare and all(isinstance(v, torch.Tensor) for v in bare.values()):
        keys = ", ".join(repr(k) for k in list(bare)[:2])
        raise EdgeqError(
            f"'{path}' is not an edgeq checkpoint nor a VPG snapshot: a state dict of another model (keys "
            f"{keys}, ...), not of VPG's reinforcement_net (push_color_trunk.*, ..., "
            "pushnet.push-conv1.weight)"
        )
    raise EdgeqError(
        f"'{path}' is not an edgeq checkpoint (no format '{FORMAT}') nor a VPG snapshot; "
        "make one with 'edgeq init' or 'edgeq train'"
    )


def _from_payload(obj: Dict[str, Any], path: Path, digest: str) -> Checkpoint:
    version = obj.get("version")
    if version != VERSION:
        raise EdgeqError(f"'{path}': checkpoint version {version!r} not supported (reads {VERSION})")
    arch = obj.get("arch")
    if not isinstance(arch, str):
        raise EdgeqError(f"'{path}': checkpoint has no architecture name")
    info = model_info(arch)
    spec = ModelSpec.from_dict(obj.get("spec") or {})
    state = obj.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise EdgeqError(f"'{path}': checkpoint state_dict is missing or not a tensor dict")
    if not all(isinstance(k, str) for k in state):
        raise EdgeqError(f"'{path}': checkpoint state_dict has non-string keys")
    if spec.arch != info.name:
        raise EdgeqError(f"'{path}': spec arch '{spec.arch}' differs from checkpoint arch '{arch}'")
    check_spec_fits(spec, info.name, info.input_size, f"'{path}'")
    meta = obj.get("meta") or {}
    if not isinstance(meta, dict):
        raise EdgeqError(f"'{path}': checkpoint meta is a {type(meta).__name__}; expected a mapping")
    stored = obj.get(DIGEST_KEY)
    if stored is None:
        _log.warning(
            f"note: '{path}' carries no weight digest ({DIGEST_KEY}); loaded without an integrity check"
        )
    elif weights_digest(arch, obj.get("spec"), state) != stored:
        raise EdgeqError(
            f"'{path}' is corrupted: its arch, spec or weights do not match the digest stored "
            "when it was saved"
        )
    return Checkpoint(info.name, spec, dict(state), dict(meta), path, digest, verified=stored is not None)


def init_checkpoint(path: Union[str, Path], arch: str, seed: int = 0) -> Path:
    """Write an initial-weights checkpoint of zoo model ``arch`` (reproducible from ``seed``)."""
    info = model_info(arch)
    torch.manual_seed(seed)
    model = create_model(info.name)
    from ..version import __version__

    return save(
        path, model, info.name, meta={"init_seed": seed, "trained": False, "edgeq_version": __version__}
    )


providers.register("checkpoint", load)  # the runtime's torch rows read a .pt / .pth with it
