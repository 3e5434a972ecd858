"""``edgeq distill``: train a narrow draft FCN to reproduce a policy's coarse Q maps.

A draft (``fcn-160-4l-w4``, say) has the policy's geometry (input size, 20 x 20 output, rotations,
preprocessing: the draft's spec is the policy's with the draft's arch) at a fraction of its MACs,
so that it can propose where the policy's float cells graph decides (docs/design.md §6).

- States: the policy's own calibration stream, :func:`edgeq.data.policy_states.scene_states` of
  ``(images, seed)`` with whole episodes, the call and cache ``edgeq calibrate`` uses (no rollout
  when that cache holds enough). Seeds of held-out streams (``seed + HELDOUT_OFFSET``, calibrate's
  refine bound; ``seed + COMPARE_OFFSET``, compare's states) are never trained on:
  :func:`check_training_seed` refuses them, for the seed asked and for the states' own record.
- Inputs: the ``(K, 4, R, R)`` batch of each state built by the runtime's
  :class:`~edgeq.runtime.preprocess.Preprocessor`, so the draft sees what it sees when deployed.
- Teacher: the policy's Q maps ``(K, 2, o, o)`` per state on the ``ort-fp32`` backend, kept in one
  ``<policy stem>-<sha12>-teacher-<key16>.npz`` beside the output (:func:`teacher_outputs`; the
  key digests the policy's bytes, the backend, ONNX Runtime's version and every state; each
  state's output carries :func:`~edgeq.data.policy_states.output_digests`' digest). A rerun reads
  it; a file that does not check out is a one-line note and is computed again.
- Loss (:func:`distill_loss`): ``top`` weights what decides; ``mse`` is the plain fit.
- Adam with a cosine schedule over every step, BatchNorm in train mode, seeded, ``threads`` torch
  threads. The last ``val_share`` of the states (the stream's last scenes) are held back for the
  per-epoch line only: loss, val loss, val top-cell gap (draft best minus the draft at the
  teacher's best cell, Q units) and val argmax agreement.
- Files beside ``output`` (``draft.pt``): ``draft.pt.resume`` (weights, optimizer, schedule, RNGs,
  history; written atomically every epoch, removed once the draft is written), ``draft.log`` (the
  options and one line per epoch), ``draft.loss.png`` (the curves). Without ``resume`` an
  existing output or resume file is refused; with it the run continues where it stopped and ends
  with the weights an uninterrupted run ends with.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from ..errors import EdgeqError, MissingDependency, choice_error, first_line
from ..fileio import PathLike, atomic_path, atomic_write_text, file_sha256, save_figure
from ..runtime.spec import ModelSpec

LOSSES = ("top", "mse")
TEACHER_BACKEND = "ort-fp32"
RESUME_FORMAT = "edgeq-distill-resume"
TEACHER_FORMAT = 1
MAX_IMAGES = 100_000
MAX_EPOCHS = 10_000
MAX_BATCH_STATES = 256
MAX_WEIGHT = 1e6
#: options a resumed run may change (the others decide the weights)
RESUMABLE = ("threads", "resume")
_log = logging.getLogger("edgeq")


@dataclass(frozen=True)
class DistillOptions:
    """How a draft is distilled (see the module doc)."""

    images: int = 1000  # training states of the seed stream (calibrate's default set)
    epochs: int = 30
    batch_states: int = 4  # states per step (each K rotations: 64 images at K = 16)
    lr: float = 1e-3  # Adam's peak learning rate (cosine to 0 over all steps)
    seed: int = 0  # state stream, weights and order; < HELDOUT_OFFSET
    threads: Optional[int] = None  # torch threads (None: torch's default)
    scenes: str = "random"  # policy-state scene kind (edgeq.data.policy_states.SCENES)
    #: mse | top. mse is the default: on the shipped policy's states (w4, 8 epochs) it left the
    #: draft a validation top-cell gap of 0.070 Q against top's 0.201 (docs/design.md §6.7)
    loss: str = "mse"
    top_weight: float = 4.0  # alpha: extra weight of the cells near the state's best
    top_tau: float = 0.05  # tau, Q units: how near the best a cell must be for that weight
    rank_weight: float = 1.0  # lambda: weight of the ranking term
    val_share: float = 0.1  # the last share of the states, for the progress line only
    resume: bool = False

    def check(self) -> None:
        from ..data.policy_states import SCENES
        from ..runtime.bounds import MAX_THREADS, finite, whole

        def bounded(fn: Callable[..., Any], name: str, *args: Any) -> None:
            try:
                fn(name, getattr(self, name), *args)
            except EdgeqError as e:
                raise EdgeqError(str(e), params=(name,)) from None

        bounded(whole, "images", 1, MAX_IMAGES)
        bounded(whole, "epochs", 1, MAX_EPOCHS)
        bounded(whole, "batch_states", 1, MAX_BATCH_STATES)
        bounded(finite, "lr", 0.0, 1.0, True)
        bounded(whole, "seed", 0, 2**32 - 1)
        check_training_seed(self.seed)
        if self.threads is not None:
            bounded(whole, "threads", 1, MAX_THREADS)
        if self.scenes not in SCENES:
            raise choice_error("scenes", self.scenes, SCENES)
        if self.loss not in LOSSES:
            raise choice_error("loss", self.loss, LOSSES)
        bounded(finite, "top_weight", 0.0, MAX_WEIGHT)
        bounded(finite, "top_tau", 0.0, MAX_WEIGHT, True)
        bounded(finite, "rank_weight", 0.0, MAX_WEIGHT)
        bounded(finite, "val_share", 0.0, 0.5)


def check_training_seed(seed: int, where: str = "seed") -> None:
    """A stream that may be trained on: below :data:`HELDOUT_OFFSET`, so it is no seed's held-out
    stream (``s + HELDOUT_OFFSET``, calibrate's refine bound) nor compare's (``s + COMPARE_OFFSET``)."""
    from ..data.policy_states import COMPARE_OFFSET, HELDOUT_OFFSET

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < HELDOUT_OFFSET:
        raise EdgeqError(
            f"{where} {seed!r} is not accepted for training: seeds {HELDOUT_OFFSET:,} and above name "
            f"held-out streams (seed + {HELDOUT_OFFSET:,}: calibrate's refine bound; seed + "
            f"{COMPARE_OFFSET:,}: compare's states), never trained on; expected 0 .. {HELDOUT_OFFSET - 1:,}",
            params=("seed",),
        )


# -- the loss ------------------------------------------------------------------------------------
def distill_loss(
    draft: torch.Tensor,
    teacher: torch.Tensor,
    kind: str = "top",
    top_weight: float = 4.0,
    top_tau: float = 0.05,
    rank_weight: float = 1.0,
) -> torch.Tensor:
    """Mean over states of the per-state loss; ``draft`` and ``teacher`` are ``(B, M)``: every Q
    value of a state (all rotations and primitives) in one row.

    ``mse``: ``mean((d - t)^2)``. ``top``, with ``t*`` the teacher's best value of the state and
    ``d*`` the draft's value at that cell::

        mean(w (d - t)^2) + rank_weight * mean(relu((d - d*) - (t - t*))^2),
        w = 1 + top_weight * exp((t - t*) / top_tau)

    The first term fits every cell, the cells near the top more; the second costs every cell the
    draft puts nearer to (or above) its value at the teacher's best than the teacher does: what
    makes "draft best minus draft at the policy's cell", the bound a draft proposes within, large.
    """
    if draft.shape != teacher.shape or draft.dim() != 2:
        raise EdgeqError(
            f"draft {tuple(draft.shape)} and teacher {tuple(teacher.shape)}: expected (B, M) both"
        )
    if kind == "mse":
        return ((draft - teacher) ** 2).mean()
    if kind != "top":
        raise choice_error("loss", kind, LOSSES)
    t_best, best = teacher.max(dim=1, keepdim=True)
    w = 1.0 + top_weight * torch.exp((teacher - t_best) / top_tau)
    fit = (w * (draft - teacher) ** 2).mean(dim=1)
    d_best = draft.gather(1, best)
    rank = (torch.relu((draft - d_best) - (teacher - t_best)) ** 2).mean(dim=1)
    return (fit + rank_weight * rank).mean()


def top_cell_stats(draft: np.ndarray, teacher: np.ndarray) -> Dict[str, float]:
    """Over states (rows of ``(B, M)``): mean gap ``max d - d[argmax t]`` (Q units, >= 0) and the
    share of states whose argmax cells agree."""
    best = teacher.argmax(axis=1)
    at_best = draft[np.arange(len(draft)), best]
    return {
        "gap": float((draft.max(axis=1) - at_best).mean()),
        "agree": float((draft.argmax(axis=1) == best).mean()),
    }


# -- the policy, the arch, the states ------------------------------------------------------------
def policy_spec(policy: Path) -> ModelSpec:
    """The fp32 ONNX policy's spec (its digest verified); anything else is refused in one line."""
    from ..runtime.onnx_meta import read_spec

    if policy.suffix.lower() != ".onnx":
        raise EdgeqError(
            f"policy '{policy}' is not an ONNX file; expected the policy's fp32 .onnx (edgeq export)",
            params=("policy",),
        )
    spec, info = read_spec(policy)
    if info.get("precision") != "fp32":
        raise EdgeqError(
            f"policy '{policy}' is {info.get('precision')!r}; expected the fp32 ONNX file the INT8 "
            "one was calibrated from (its Q maps are the teacher)",
            params=("policy",),
        )
    return spec


def draft_spec(arch: str, spec: ModelSpec, policy: Path) -> ModelSpec:
    """The draft's spec: the policy's with ``arch``, refused when ``arch``'s input size, output
    size or rotations differ from the policy's (both named, and the zoo models that fit)."""
    from ..models import create_model, default_spec, list_models, model_info

    info = model_info(arch)
    own = default_spec(info.name)
    with torch.device("meta"):
        out = create_model(info.name).eval()(torch.empty(1, 4, info.input_size, info.input_size))
    have = {"input size": info.input_size, "output size": int(out.shape[-1]), "rotations": own.num_rotations}
    want = {"input size": spec.input_size, "output size": spec.output_size, "rotations": spec.num_rotations}
    diff = [f"{k} {have[k]} vs {want[k]}" for k in have if have[k] != want[k]]
    if diff:
        fits = [
            n
            for n in list_models()
            if model_info(n).family == "fcn"
            and model_info(n).input_size == spec.input_size
            and default_spec(n).num_rotations == spec.num_rotations
        ]
        raise EdgeqError(
            f"arch '{info.name}' does not fit policy '{policy.name}' ({spec.arch}): {', '.join(diff)} "
            f"(draft vs policy); a draft keeps the policy's input size, output size and rotations; "
            f"accepted for this policy: {', '.join(fits) or 'none in the zoo'}",
            params=("arch",),
        )
    return replace(spec, arch=info.name)


def training_states(policy: Path, options: DistillOptions, progress: bool = False) -> Any:
    """The policy's calibration stream of ``options.seed`` (``images`` states, whole episodes):
    :func:`~edgeq.data.policy_states.scene_states` as ``edgeq calibrate`` calls it, same cache."""
    from ..data.policy_states import RolloutOptions, scene_states

    check_training_seed(options.seed)
    states = scene_states(
        policy, options.images, options.seed, None, RolloutOptions(scenes=options.scenes), progress=progress
    )
    check_states(states)
    return states


def check_states(states: Any) -> None:
    """States that may be trained on: heightmap arrays whose record (if any) names a training
    stream, never a held-out one."""
    colors, depths = getattr(states, "colors", None), getattr(states, "depths", None)
    if not isinstance(colors, np.ndarray) or not isinstance(depths, np.ndarray) or len(colors) != len(depths):
        raise EdgeqError("distill states must hold colors (N, H, W, 3) and depths (N, H, W) arrays")
    meta = getattr(states, "meta", None) or {}
    if "seed" in meta:
        check_training_seed(meta["seed"], "states of seed")
    if meta.get("per_scene") is not None:
        raise EdgeqError(
            f"states of {meta.get('per_scene')} per scene are a held-out sampling (calibrate's refine "
            "bound, compare); distill trains on whole episodes of a training stream"
        )


# -- the teacher ---------------------------------------------------------------------------------
def _ort_version() -> str:
    try:
        import onnxruntime

        return str(onnxruntime.__version__)
    except ImportError:  # the backend says which extra installs it
        return "?"


def teacher_key(policy: Path, spec: ModelSpec, states: Any) -> Dict[str, Any]:
    """Everything the teacher's outputs depend on: the policy's bytes, the backend, ONNX Runtime's
    version, the input contract and every state's colour and depth bytes (in order)."""
    h = hashlib.sha256()
    for color, depth in zip(states.colors, states.depths):
        for a in (np.ascontiguousarray(color), np.ascontiguousarray(depth, dtype=np.float32)):
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.data)
    return {
        "format": TEACHER_FORMAT,
        "policy_sha256": file_sha256(policy),
        "backend": TEACHER_BACKEND,
        "onnxruntime": _ort_version(),
        "contract": json.loads(json.dumps(asdict(replace(spec, extra={})))),
        "count": len(states.colors),
        "states": h.hexdigest(),
    }


def teacher_file(policy: Path, key: Dict[str, Any], folder: Path) -> Path:
    name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return folder / f"{policy.stem}-{key['policy_sha256'][:12]}-teacher-{name}.npz"


def _load_teacher(path: Path, key: Dict[str, Any], states: Any, shape: Sequence[int]) -> Optional[np.ndarray]:
    """The outputs kept at ``path`` for ``key``, or None (absent; or not usable: one note)."""
    from ..data.policy_states import output_digests
    from ..runtime.bounds import json_text

    if not path.is_file():
        return None
    bad = f"teacher cache '{path}'"
    try:
        with np.load(path, allow_pickle=False) as z:
            if not {"outputs", "key", "digests"} <= set(z.files):
                raise EdgeqError(f"{bad} lacks outputs, key or digests")
            if json_text(str(z["key"]), f"{bad}: its key") != json.loads(json.dumps(key)):
                raise EdgeqError(f"{bad} was made for another policy, backend or state set")
            outputs, digests = z["outputs"], [str(d) for d in z["digests"]]
        want = (len(states.colors),) + tuple(shape)
        if outputs.dtype != np.float32 or outputs.shape != want or not np.isfinite(outputs).all():
            raise EdgeqError(f"{bad} holds {outputs.dtype} {outputs.shape}; expected finite float32 {want}")
        got = output_digests(key["policy_sha256"], TEACHER_BACKEND, states.colors, states.depths, outputs)
        if got != digests:
            raise EdgeqError(f"{bad}: its outputs do not match their digests")
    except EdgeqError as e:
        _log.warning(f"note: {e}; computing the teacher again (the file is replaced)")
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        _log.warning(f"note: {bad} is not readable ({first_line(e, limit=160)}); computing the teacher again")
        return None
    return outputs


def teacher_outputs(
    policy: Path, spec: ModelSpec, states: Any, folder: Path, threads: Optional[int], progress: bool = False
) -> Dict[str, Any]:
    """``{"outputs": (N, K, 2, o, o) float32, "path": the cache, "computed": bool, "key": its
    key}`` (:func:`teacher_key`): the policy's
    Q maps on every state, from the cache in ``folder`` or computed on ``ort-fp32`` (and cached)."""
    from ..data.policy_states import output_digests
    from ..progress import progress_bar
    from ..runtime.backends import open_backend
    from ..runtime.backends.base import q_maps
    from ..runtime.preprocess import Preprocessor

    key = teacher_key(policy, spec, states)
    path = teacher_file(policy, key, folder)
    shape = (spec.num_rotations, 2, spec.output_size, spec.output_size)
    kept = _load_teacher(path, key, states, shape)
    if kept is not None:
        return {"outputs": kept, "path": path, "computed": False, "key": key}
    pre = Preprocessor(spec)
    n = len(states.colors)
    outputs = np.empty((n,) + shape, dtype=np.float32)
    backend, _, _ = open_backend(TEACHER_BACKEND, policy, threads)
    with backend, progress_bar(f"teacher Q maps of {policy.name}", n, progress) as advance:
        for i in range(n):
            outputs[i] = q_maps(backend, pre(states.colors[i], states.depths[i]))
            advance(1)
    if not np.isfinite(outputs).all():
        raise EdgeqError(f"policy '{policy}' returned non-finite Q values on these states")
    digests = output_digests(key["policy_sha256"], TEACHER_BACKEND, states.colors, states.depths, outputs)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                outputs=outputs,
                key=np.asarray(json.dumps(key, sort_keys=True)),
                digests=np.asarray(digests),
            )
    return {"outputs": outputs, "path": path, "computed": True, "key": key}


# -- the files beside the output -----------------------------------------------------------------
@dataclass(frozen=True)
class DistillFiles:
    output: Path
    resume: Path
    log: Path
    plot: Path

    @classmethod
    def beside(cls, output: Path) -> DistillFiles:
        stem = output.with_suffix("")
        return cls(
            output,
            output.with_name(output.name + ".resume"),
            stem.with_name(stem.name + ".log"),
            stem.with_name(stem.name + ".loss.png"),
        )


@dataclass
class DistillResult:
    output: Path
    files: DistillFiles
    teacher: Path
    teacher_computed: bool
    history: List[Dict[str, float]] = field(default_factory=list)
    train_states: int = 0
    val_states: int = 0


def _check_files(files: DistillFiles, resume: bool) -> None:
    if not resume:
        if files.output.exists():
            raise EdgeqError(
                f"'{files.output}' exists; distill does not write over a draft: give another output, "
                "delete it, or continue an interrupted run with resume",
                params=("resume",),
            )
        if files.resume.exists():
            raise EdgeqError(
                f"'{files.resume}' holds an interrupted distillation of '{files.output.name}': continue it "
                "with resume, or delete it",
                params=("resume",),
            )
    elif not files.resume.is_file():
        done = " (the draft is written: that run finished)" if files.output.exists() else ""
        raise EdgeqError(
            f"resume: '{files.resume}' does not exist, nothing to continue{done}", params=("resume",)
        )


def _save_resume(path: Path, payload: Dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _load_resume(path: Path, run: Dict[str, Any]) -> Dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unreadable, truncated or foreign content: one line
        raise EdgeqError(f"cannot read resume state '{path}': {first_line(e)}") from None
    keys = ("run", "epoch", "model", "optimizer", "schedule", "numpy_rng", "torch_rng", "history")
    if (
        not isinstance(state, dict)
        or state.get("format") != RESUME_FORMAT
        or not all(k in state for k in keys)
    ):
        raise EdgeqError(f"'{path}' is not an edgeq distill resume file")
    saved = state.get("run") if isinstance(state.get("run"), dict) else {}
    diff = [f"{k} {saved.get(k)!r} -> {v!r}" for k, v in run.items() if k != "options" and saved.get(k) != v]
    opts = saved.get("options") if isinstance(saved.get("options"), dict) else {}
    diff += [
        f"{k} {opts.get(k)!r} -> {v!r}"
        for k, v in run["options"].items()
        if k not in RESUMABLE and opts.get(k) != v
    ]
    if diff:
        raise EdgeqError(f"cannot resume '{path}' with another run: {'; '.join(diff)}")
    return state


def _log_text(header: List[str], history: List[Dict[str, float]]) -> str:
    lines = list(header) + [epoch_line(h) for h in history]
    return "\n".join(lines) + "\n"


def epoch_line(h: Dict[str, float]) -> str:
    """One epoch as the progress line and the log say it."""
    val = (
        f"val loss {h['val_loss']:.5g}, top-cell gap {h['val_gap']:.4f}, argmax agreement "
        f"{100 * h['val_agree']:.1f}%"
        if "val_loss" in h
        else "no validation states"
    )
    return f"epoch {int(h['epoch'])}/{int(h['epochs'])}: loss {h['loss']:.5g}, {val}, lr {h['lr']:.3g}"


def plot_history(history: List[Dict[str, float]], path: Path, title: str) -> Path:
    """Loss and val loss (log scale), val top-cell gap and agreement, per epoch, as a PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingDependency("matplotlib", "tools", "distill's loss plot") from None
    ep = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    a.plot(ep, [h["loss"] for h in history], label="loss", color="tab:blue")
    if all("val_loss" in h for h in history):
        a.plot(ep, [h["val_loss"] for h in history], label="val loss", color="tab:orange")
        b.plot(ep, [h["val_gap"] for h in history], label="val top-cell gap (Q)", color="tab:red")
        b2 = b.twinx()
        b2.plot(ep, [100 * h["val_agree"] for h in history], label="val argmax agreement", color="tab:green")
        b2.set_ylabel("argmax agreement (%)")
        lines = b.get_lines() + b2.get_lines()  # one legend for both axes, below the curves
        b.legend(
            lines, [ln.get_label() for ln in lines], loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2
        )
    from matplotlib.ticker import MaxNLocator

    for ax in (a, b):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_ylabel("loss")
    a.legend()
    b.set_xlabel("epoch")
    b.set_ylabel("top-cell gap (Q units)")
    fig.tight_layout()
    fig.suptitle(title)
    return save_figure(fig, path)


# -- the run -------------------------------------------------------------------------------------
def _batch(pre: Any, states: Any, idx: Sequence[int]) -> torch.Tensor:
    return torch.from_numpy(np.concatenate([pre(states.colors[i], states.depths[i]) for i in idx]))


def _evaluate(
    model: torch.nn.Module,
    batch: Callable[[Sequence[int]], torch.Tensor],
    teacher: np.ndarray,
    idx: Sequence[int],
    loss_fn: Callable[..., torch.Tensor],
    bs: int,
) -> Dict[str, float]:
    """Validation figures of ``model`` on the states ``idx`` (``batch(part)``: their network input)."""
    model.eval()
    ds, ts = [], []
    with torch.no_grad():
        for b in range(0, len(idx), bs):
            part = list(idx[b : b + bs])
            ds.append(model(batch(part)).reshape(len(part), -1))
            ts.append(torch.from_numpy(teacher[part]).reshape(len(part), -1))
    d, t = torch.cat(ds), torch.cat(ts)
    stats = top_cell_stats(d.numpy(), t.numpy())
    model.train()
    return {"val_loss": float(loss_fn(d, t)), "val_gap": stats["gap"], "val_agree": stats["agree"]}


def distill(
    policy_onnx: PathLike,
    arch: str,
    output: PathLike,
    options: DistillOptions = DistillOptions(),
    states: Any = None,
    progress: bool = False,
    on_epoch: Optional[Callable[[Dict[str, float]], None]] = None,
) -> DistillResult:
    """Distil ``policy_onnx`` (fp32 ONNX) into zoo model ``arch``, written to ``output`` (an edgeq
    checkpoint). ``states``: heightmaps to train on instead of the policy's calibration stream
    (arrays ``colors``/``depths``, checked like the stream). ``on_epoch`` is called with each
    epoch's figures after its resume state is written."""
    from ..models import checkpoint, create_model
    from ..progress import Bar, note
    from ..runtime.preprocess import Preprocessor
    from ..version import __version__

    options.check()
    policy, output = Path(policy_onnx), Path(output)
    spec = policy_spec(policy)
    dspec = draft_spec(arch, spec, policy)
    files = DistillFiles.beside(output)
    _check_files(files, options.resume)
    if options.threads is not None:
        torch.set_num_threads(options.threads)
    states = training_states(policy, options, progress) if states is None else states
    check_states(states)
    n = len(states.colors)
    if n < 1:
        raise EdgeqError("distill needs at least one state")
    teacher = teacher_outputs(policy, spec, states, output.parent, options.threads, progress)
    targets = teacher["outputs"]
    n_val = min(n - 1, max(1, round(n * options.val_share))) if options.val_share > 0 and n > 1 else 0
    train_idx, val_idx = list(range(n - n_val)), list(range(n - n_val, n))
    steps_per_epoch = math.ceil(len(train_idx) / options.batch_states)
    total = steps_per_epoch * options.epochs
    kw = {
        "kind": options.loss,
        "top_weight": options.top_weight,
        "top_tau": options.top_tau,
        "rank_weight": options.rank_weight,
    }

    def loss_fn(d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return distill_loss(d, t, **kw)

    torch.manual_seed(options.seed)
    model = create_model(dspec.arch).train()
    opt = torch.optim.Adam(model.parameters(), lr=options.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, total) / total))
    )
    rng = np.random.default_rng(options.seed)
    run = {  # what a resumed run must share with the run it continues
        "policy_sha256": teacher["key"]["policy_sha256"],
        "arch": dspec.arch,
        "states": teacher["key"]["states"],
        "options": asdict(options),
    }
    history: List[Dict[str, float]] = []
    start = 0
    if options.resume:
        state = _load_resume(files.resume, run)
        try:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["schedule"])
            rng.bit_generator.state = state["numpy_rng"]
            torch.set_rng_state(state["torch_rng"])
            history = [dict(h) for h in state["history"]]
            start = int(state["epoch"])
        except (KeyError, RuntimeError, ValueError, TypeError) as e:
            raise EdgeqError(
                f"'{files.resume}' is not a usable resume state of this run: {first_line(e, limit=160)}"
            ) from None
        if not 0 <= start <= options.epochs or len(history) != start:
            raise EdgeqError(
                f"'{files.resume}' says {start} epochs done with {len(history)} recorded; expected "
                f"0 .. {options.epochs} and one record each"
            )
    header = [
        f"edgeq distill {__version__}: {policy.name} ({spec.arch}, sha256 {run['policy_sha256'][:12]}) -> "
        f"{output.name} ({dspec.arch})",
        f"states: {getattr(states, 'description', f'{n} heightmaps')}; {len(train_idx)} trained on, "
        f"{len(val_idx)} (the last) for validation",
        f"teacher: {TEACHER_BACKEND} Q maps, {teacher['path'].name}",
        "options: " + ", ".join(f"{k}={v}" for k, v in asdict(options).items()),
    ]
    pre = Preprocessor(spec)
    with Bar("distill", total, progress, completed=start * steps_per_epoch) as bar:
        for epoch in range(start, options.epochs):
            order = rng.permutation(len(train_idx))
            losses = []
            for b in range(0, len(order), options.batch_states):
                idx = [train_idx[int(i)] for i in order[b : b + options.batch_states]]
                d = model(_batch(pre, states, idx)).reshape(len(idx), -1)
                t = torch.from_numpy(targets[idx]).reshape(len(idx), -1)
                loss = loss_fn(d, t)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                value = float(loss.detach())
                losses.append(value * len(idx))
                bar.advance(1, f"epoch {epoch + 1}/{options.epochs} loss {value:.4g}")
            rec: Dict[str, float] = {
                "epoch": epoch + 1,
                "epochs": options.epochs,
                "loss": sum(losses) / len(train_idx),
                "lr": opt.param_groups[0]["lr"],
            }
            if val_idx:
                batch = functools.partial(_batch, pre, states)
                rec.update(_evaluate(model, batch, targets, val_idx, loss_fn, options.batch_states))
            history.append(rec)
            _save_resume(
                files.resume,
                {
                    "format": RESUME_FORMAT,
                    "version": 1,
                    "run": run,
                    "epoch": epoch + 1,
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "schedule": sched.state_dict(),
                    "numpy_rng": rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(),
                    "history": history,
                },
            )
            atomic_write_text(files.log, _log_text(header, history))
            plot_history(history, files.plot, f"{dspec.arch} distilled from {policy.name}")
            if progress:
                note(epoch_line(rec))
            if on_epoch is not None:
                on_epoch(dict(rec))
    model.eval()
    meta = {
        "distilled_from": policy.name,
        "policy_sha256": run["policy_sha256"],
        "policy_arch": spec.arch,
        "states": {
            k: v
            for k, v in (getattr(states, "meta", None) or {}).items()
            if k in ("seed", "count", "scene_kind", "sampling", "per_scene", "scenes")
        },
        "train_states": len(train_idx),
        "val_states": len(val_idx),
        "options": asdict(options),
        "final": history[-1] if history else {},
        "trained": True,
        "edgeq_version": __version__,
    }
    checkpoint.save(output, model, dspec.arch, dspec, meta=meta)
    files.resume.unlink()
    return DistillResult(
        output, files, teacher["path"], teacher["computed"], history, len(train_idx), len(val_idx)
    )
