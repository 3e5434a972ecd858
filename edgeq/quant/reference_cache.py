"""The fp32 reference of a state set, computed once: what calibrate's report and compare share.

A fidelity report runs model A (the fp32 policy) on every state it judges; that pass is the
same for every INT8 file judged on those states, so it is kept:

- policy states rolled out with ``keep_outputs`` (the held-out and compare sets of
  :func:`edgeq.data.policy_states.scene_states`) already hold A's network output on each state,
  computed while the rollout decided on it: :func:`outputs_of` takes them when they are this
  model's (sha256) on this backend and each chosen state's digest of (model, backend, state,
  output), :func:`edgeq.data.policy_states.output_digests`, is the one the rollout recorded;
- otherwise :func:`load` / :func:`save` keep A's outputs in
  ``<cache_dir>/<model stem>-<sha12>-reference-<key16>.npz`` (default ``cache_dir``: the
  ``policy-states`` folder beside the model), ``key`` a SHA-256 of the model's bytes, the backend,
  the library versions, the model's input contract and the states themselves (:func:`states_digest`
  of the chosen heightmaps' bytes, in order), and beside the outputs their digest with that key
  (:func:`outputs_digest`), so outputs edited in place (negated, say) no longer match it.

Caches are untrusted input: a file that does not parse, names another key, carries no digest or
one its outputs do not match, or holds arrays of another shape, type or non-finite values is
reported in one line on the ``edgeq`` logger and computed again (replacing it); kept rollout
outputs that fail their digests are not used (the reference is computed and cached). A digest is
not a signature: it catches an edit, not someone who recomputes it. Torch-free.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_path, file_sha256
from ..runtime.spec import ModelSpec

FORMAT = 1
MAX_OUTPUT_BYTES = 4 << 30  # the outputs array of one reference file, uncompressed
CONTRACT = (
    "input_size",
    "output_size",
    "num_rotations",
    "heightmap_size",
    "resolution",
    "workspace",
    "align_corners",
)
_log = logging.getLogger("edgeq")


def states_digest(source: Any, indices: Sequence[int], size: Optional[Tuple[int, int]] = None) -> str:
    """SHA-256 of the chosen heightmaps (colour and depth bytes, shapes, in order): the state set's
    identity. ``size``: read through ``source.check`` (a heightmap of another size is refused)."""
    h = hashlib.sha256()
    colors, depths = getattr(source, "colors", None), getattr(source, "depths", None)
    for i in indices:
        if isinstance(colors, np.ndarray) and isinstance(depths, np.ndarray):  # policy states: no copy
            color, depth = colors[int(i)], depths[int(i)]
        elif size is not None:
            color, depth = source.check(int(i), size)
        else:
            color, depth = source[int(i)]
        for a in (np.ascontiguousarray(color), np.ascontiguousarray(depth, dtype=np.float32)):
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.data)
    return h.hexdigest()


def _library_versions() -> Dict[str, str]:
    out = {}
    for name in ("onnxruntime", "openvino"):
        try:
            mod = __import__(name)
            out[name] = str(getattr(mod, "__version__", "?"))
        except ImportError:
            continue
    return out


def reference_key(model: PathLike, backend: str, spec: ModelSpec, digest: str) -> Dict[str, Any]:
    """Everything A's outputs on a state set depend on."""
    contract = {k: getattr(spec, k) for k in CONTRACT}
    return {
        "format": FORMAT,
        "model_sha256": file_sha256(model),
        "backend": backend,
        "states": digest,
        "contract": json.loads(json.dumps(contract)),
        "libraries": _library_versions(),
    }


def cache_path(model: PathLike, key: Dict[str, Any], cache_dir: Optional[PathLike] = None) -> Path:
    model = Path(model)
    folder = Path(cache_dir) if cache_dir is not None else model.parent / "policy-states"
    name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return folder / f"{model.stem}-{key['model_sha256'][:12]}-reference-{name}.npz"


def outputs_digest(key: Dict[str, Any], outputs: np.ndarray) -> str:
    """SHA-256 of a reference file's key (the model's sha256, the states' digest, the backend ...)
    and the outputs kept for it: what the file carries so that its outputs cannot change alone."""
    a = np.ascontiguousarray(outputs, dtype=np.float32)
    h = hashlib.sha256(json.dumps(key, sort_keys=True).encode())
    h.update(f"{a.dtype}{a.shape}".encode())
    h.update(a.data)
    return h.hexdigest()


def outputs_of(source: Any, indices: Sequence[int], model: PathLike, backend: str) -> Optional[np.ndarray]:
    """The outputs a rollout kept on these states, when they are ``model``'s (sha256) on ``backend``
    and every chosen state's recorded digest matches its state and output (else None: one note on
    the logger when they do not match, and the caller computes the reference)."""
    from ..data.policy_states import output_digests

    outputs, meta = getattr(source, "outputs", None), getattr(source, "meta", None)
    colors, depths = getattr(source, "colors", None), getattr(source, "depths", None)
    if not all(isinstance(a, np.ndarray) for a in (outputs, colors, depths)) or not isinstance(meta, dict):
        return None
    sha = file_sha256(model)
    if meta.get("outputs_backend") != backend or meta.get("model_sha256") != sha:
        return None
    idx = np.asarray([int(i) for i in indices], dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= len(outputs)):
        return None
    recorded = meta.get("outputs_digests")
    if not isinstance(recorded, list) or len(recorded) < len(outputs):
        _log.warning(
            f"note: the outputs kept with {getattr(source, 'description', 'these states')} carry no "
            "digests (an older edgeq); computing the fp32 reference instead"
        )
        return None
    got = output_digests(
        sha, backend, (colors[i] for i in idx), (depths[i] for i in idx), (outputs[i] for i in idx)
    )
    bad = [int(i) for i, d in zip(idx, got) if recorded[int(i)] != d]
    if bad:
        _log.warning(
            f"note: the outputs kept with {getattr(source, 'description', 'these states')} do not match "
            f"their digests at {len(bad)} of {len(idx)} states (first: state {bad[0]}); computing the fp32 "
            "reference instead"
        )
        return None
    return outputs[idx]


def load(path: Path, key: Dict[str, Any], count: int, shape: Tuple[int, ...]) -> Optional[np.ndarray]:
    """The outputs kept at ``path`` for ``key`` (``count`` arrays of ``shape``), or None (absent or
    not usable: one note on the logger, then the caller computes and replaces it)."""
    from ..runtime.bounds import json_text

    if not path.is_file():
        return None
    bad = f"fp32 reference cache '{path}'"
    try:
        with np.load(path, allow_pickle=False) as z:
            if not {"outputs", "key"} <= set(z.files):
                raise EdgeqError(f"{bad} lacks outputs or key")
            size = z.zip.getinfo("outputs.npy").file_size
            if size > MAX_OUTPUT_BYTES:
                raise EdgeqError(
                    f"{bad}: its outputs array is {size:,} bytes; accepted: at most {MAX_OUTPUT_BYTES:,}"
                )
            stored = json_text(str(z["key"]), f"{bad}: its key")
            if stored != json.loads(json.dumps(key)):
                raise EdgeqError(f"{bad} was made for another model, backend or state set")
            outputs = z["outputs"]
            digest = str(z["digest"]) if "digest" in z.files else ""
    except EdgeqError as e:
        _log.warning(f"note: {e}; computing the reference again (the file is replaced)")
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        first = str(e).splitlines()[0] if str(e) else "no details"
        _log.warning(
            f"note: {bad} is not readable ({type(e).__name__}: {first[:200]}); "
            "computing the reference again (the file is replaced)"
        )
        return None
    want = (count,) + tuple(shape)
    if outputs.dtype != np.float32 or outputs.shape != want or not np.isfinite(outputs).all():
        _log.warning(
            f"note: {bad} holds {outputs.dtype} {outputs.shape} (finite: "
            f"{bool(np.isfinite(outputs).all())}); expected finite float32 {want}; computing the reference "
            "again (the file is replaced)"
        )
        return None
    if digest != outputs_digest(key, outputs):
        _log.warning(
            f"note: {bad}: its outputs do not match {'its digest' if digest else 'any digest (none kept)'} "
            "of model, states and outputs; computing the reference again (the file is replaced)"
        )
        return None
    return outputs


def save(path: Path, key: Dict[str, Any], outputs: np.ndarray) -> Optional[Path]:
    """Keep ``outputs`` for ``key`` at ``path`` (atomically); a folder that cannot be written is a
    logged note, never an error (the report itself does not need the cache)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                outputs = np.asarray(outputs, dtype=np.float32)
                np.savez_compressed(
                    f,
                    outputs=outputs,
                    key=np.asarray(json.dumps(key, sort_keys=True)),
                    digest=np.asarray(outputs_digest(key, outputs)),
                )
    except OSError as e:
        _log.warning(f"note: the fp32 reference was not cached at '{path}' ({type(e).__name__}: {e})")
        return None
    return path


def state_set(source: Any, indices: Sequence[int], size: Optional[Tuple[int, int]] = None) -> Dict[str, Any]:
    """What an INT8 file records of the states its refine bound was fitted on (and compare checks):
    their count, digest (:func:`states_digest`) and, for policy states, the scene set they come from."""
    entry: Dict[str, Any] = {"count": len(indices), "digest": states_digest(source, indices, size)}
    meta = getattr(source, "meta", None)
    if isinstance(meta, dict):
        for k in ("seed", "sampling", "per_scene", "scenes", "scene_kind", "model_sha256"):
            if k in meta:
                entry[k] = meta[k]
    return entry


def bound_note(info: Dict[str, Any], states: Dict[str, Any]) -> str:
    """Whether a file's refine bound (an INT8 file's, or a draft's: ``draft``) was fitted on
    ``states`` (a :func:`state_set`), in words."""
    if not isinstance(info.get("refine"), dict):
        return "no refine bound in the file"
    record = info.get("draft") if isinstance(info.get("draft"), dict) else info.get("calibration")
    fitted = record.get("heldout_states") if isinstance(record, dict) else None
    if not isinstance(fitted, dict) or not isinstance(fitted.get("digest"), str):
        return "the file does not record the states its refine bound was fitted on (made by an older edgeq)"
    if fitted["digest"] == states.get("digest"):
        return "the file's refine bound WAS fitted on these states"
    same_set = all(
        fitted.get(k) == states.get(k) and fitted.get(k) is not None
        for k in ("seed", "sampling", "model_sha256")
    )
    if same_set:
        return "these states overlap the ones the file's refine bound was fitted on (the same scene set)"
    return "the file's refine bound was not fitted on these states (other scenes)"
