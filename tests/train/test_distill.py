"""`edgeq distill`: the loss by hand, learning on a fixed batch, the teacher cache, resume equal to
an uninterrupted run, refusals (arch, held-out seeds, outputs), the draft as a checkpoint that
exports. The policy is the committed tiny 160 px net (FCN 160-4L spec), the draft fcn-160-4l-w8."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Dict, List

import numpy as np
import onnxruntime as ort
import pytest
import torch

from edgeq.data.policy_states import (
    COMPARE_OFFSET,
    HELDOUT_OFFSET,
    PolicyStates,
    save_cache,
    scene_cache_file,
)
from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256
from edgeq.models import checkpoint, create_model
from edgeq.runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, read_spec
from edgeq.runtime.preprocess import Preprocessor
from edgeq.train.distill import (
    DistillFiles,
    DistillOptions,
    distill,
    distill_loss,
    teacher_outputs,
    top_cell_stats,
    training_states,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
DRAFT = "fcn-160-4l-w8"
FAST = DistillOptions(images=4, epochs=2, batch_states=2, threads=1)


@pytest.fixture
def policy(tmp_path: Path) -> Path:
    """A copy of the tiny fp32 policy (the fixtures stay read-only: caches go beside it)."""
    return Path(shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "policy.onnx"))


def _scenes() -> PolicyStates:
    with np.load(FIXTURES / "scenes.npz") as z:
        return PolicyStates(z["color"], z["depth"].astype(np.float32), "4 tabletop scenes", {})


# -- the loss ----------------------------------------------------------------------------------
def test_loss_by_hand() -> None:
    # one state, three cells: t = (1, 0.5, 0), d = (0.8, 0.9, 0.1); t* = 1 at cell 0, d* = 0.8.
    # tau = 0.5 / ln 2, alpha = 1: w = 1 + exp((t - 1) / tau) = (2, 1.5, 1.25);
    # (d - t)^2 = (0.04, 0.16, 0.01) -> mean(w (d - t)^2) = (0.08 + 0.24 + 0.0125) / 3 = 0.110833...
    # (d - d*) - (t - t*) = (0, 0.6, 0.3) -> mean(relu^2) = (0 + 0.36 + 0.09) / 3 = 0.15; lambda 2: 0.3
    t = torch.tensor([[1.0, 0.5, 0.0]], dtype=torch.float64)
    d = torch.tensor([[0.8, 0.9, 0.1]], dtype=torch.float64)
    kw = {"top_weight": 1.0, "top_tau": 0.5 / math.log(2), "rank_weight": 2.0}
    assert float(distill_loss(d, t, "top", **kw)) == pytest.approx(0.3325 / 3 + 0.3, rel=1e-12)
    assert float(distill_loss(d, t, "mse")) == pytest.approx(0.21 / 3, rel=1e-12)
    # the mean over states: a second state equal to its teacher adds 0
    both = distill_loss(torch.cat([d, t]), torch.cat([t, t]), "top", **kw)
    assert float(both) == pytest.approx((0.3325 / 3 + 0.3) / 2, rel=1e-12)
    # a draft that ranks like the teacher but sits 0.2 below everywhere: no ranking cost
    assert float(distill_loss(t - 0.2, t, "top", 0.0, 1.0, 5.0)) == pytest.approx(0.04, rel=1e-12)
    stats = top_cell_stats(d.numpy(), t.numpy())
    assert stats["gap"] == pytest.approx(0.1) and stats["agree"] == 0.0
    with pytest.raises(EdgeqError, match="loss 'huber'"):
        distill_loss(d, t, "huber")


@pytest.mark.parametrize("kind", ["top", "mse"])
def test_a_few_steps_reduce_the_loss_on_a_fixed_batch(policy: Path, kind: str, tmp_path: Path) -> None:
    states = _scenes()
    spec, _ = read_spec(policy)
    teacher = teacher_outputs(policy, spec, states, tmp_path, 1)["outputs"][:1]
    x = torch.from_numpy(Preprocessor(spec)(states.colors[0], states.depths[0]))  # one state, 16 rotations
    t = torch.from_numpy(teacher).reshape(1, -1)
    torch.manual_seed(0)
    model = create_model(DRAFT).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        loss = distill_loss(model(x).reshape(1, -1), t, kind)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(b < a for a, b in zip(losses, losses[1:])) and losses[-1] < 0.75 * losses[0], losses


# -- the teacher -------------------------------------------------------------------------------
def test_teacher_is_the_policy_on_runtime_batches_and_cached(policy: Path, tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    states = _scenes()
    spec, _ = read_spec(policy)
    first = teacher_outputs(policy, spec, states, tmp_path, 1)
    assert first["computed"] and first["path"].parent == tmp_path
    sess = ort.InferenceSession(str(policy), providers=["CPUExecutionProvider"])
    pre = Preprocessor(spec)
    for i in range(len(states)):
        ref = sess.run([OUTPUT_NAME], {INPUT_NAME: pre(states.colors[i], states.depths[i])})[0]
        assert np.array_equal(first["outputs"][i], ref)
    again = teacher_outputs(policy, spec, states, tmp_path, 1)
    assert not again["computed"] and np.array_equal(again["outputs"], first["outputs"])
    # outputs edited in place no longer match their digests: one note, computed again
    with np.load(first["path"]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["outputs"] = -arrays["outputs"]
    with open(first["path"], "wb") as f:
        np.savez(f, **arrays)
    caplog.clear()
    fixed = teacher_outputs(policy, spec, states, tmp_path, 1)
    assert fixed["computed"] and np.array_equal(fixed["outputs"], first["outputs"])
    notes = [r.getMessage() for r in caplog.records]
    assert len(notes) == 1 and "do not match their digests" in notes[0] and "\n" not in notes[0]
    first["path"].write_bytes(b"not a zip")
    assert teacher_outputs(policy, spec, states, tmp_path, 1)["computed"]
    # other states: another file
    other = PolicyStates(states.colors[:2], states.depths[:2], "2", {})
    assert teacher_outputs(policy, spec, other, tmp_path, 1)["path"] != first["path"]


# -- a run, resumed ----------------------------------------------------------------------------
def _weights(path: Path) -> Dict[str, torch.Tensor]:
    return checkpoint.load(path).state_dict


def test_resume_gives_the_uninterrupted_run(policy: Path, tmp_path: Path) -> None:
    states = _scenes()
    whole = distill(policy, DRAFT, tmp_path / "a" / "draft.pt", FAST, states=states)
    assert [h["epoch"] for h in whole.history] == [1, 2] and whole.train_states == 3 and whole.val_states == 1
    files = DistillFiles.beside(tmp_path / "b" / "draft.pt")
    seen: List[int] = []

    def die_after_first(rec: Dict[str, float]) -> None:
        seen.append(int(rec["epoch"]))
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        distill(policy, DRAFT, files.output, FAST, states=states, on_epoch=die_after_first)
    assert seen == [1] and files.resume.is_file() and not files.output.exists()
    kept = files.resume.read_bytes()
    files.resume.write_bytes(kept[: len(kept) // 2])  # a truncated resume file: one line
    with pytest.raises(EdgeqError, match="cannot read resume state") as e:
        distill(policy, DRAFT, files.output, DistillOptions(**{**vars(FAST), "resume": True}), states=states)
    assert "\n" not in str(e.value)
    files.resume.write_bytes(kept)
    with pytest.raises(EdgeqError, match="holds an interrupted distillation"):
        distill(policy, DRAFT, files.output, FAST, states=states)
    with pytest.raises(EdgeqError, match="cannot resume .* lr 0.001 -> 0.002"):
        distill(
            policy,
            DRAFT,
            files.output,
            DistillOptions(**{**vars(FAST), "lr": 2e-3, "resume": True}),
            states=states,
        )
    resumed = distill(
        policy,
        DRAFT,
        files.output,
        DistillOptions(**{**vars(FAST), "resume": True}),
        states=states,
        on_epoch=lambda rec: seen.append(int(rec["epoch"])),
    )
    assert seen == [1, 2]  # only the epoch left ran
    assert not resumed.teacher_computed  # the teacher file beside the output is read back
    a, b = _weights(whole.output), _weights(resumed.output)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.history == whole.history
    assert not files.resume.exists()
    log = files.log.read_text().splitlines()
    assert log[-2].startswith("epoch 1/2: loss ") and log[-1].startswith("epoch 2/2: loss ")
    assert "top-cell gap" in log[-1] and files.plot.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(EdgeqError, match="exists; distill does not write over a draft"):
        distill(policy, DRAFT, files.output, FAST, states=states)
    with pytest.raises(
        EdgeqError, match="resume: .* does not exist, nothing to continue .*that run finished"
    ):
        distill(policy, DRAFT, files.output, DistillOptions(**{**vars(FAST), "resume": True}), states=states)


def test_the_draft_is_a_checkpoint_that_exports(policy: Path, tmp_path: Path) -> None:
    from edgeq.export import export_onnx

    r = distill(
        policy, DRAFT, tmp_path / "draft.pt", DistillOptions(**{**vars(FAST), "epochs": 1}), states=_scenes()
    )
    ckpt = checkpoint.load(r.output)
    spec, _ = read_spec(policy)
    assert ckpt.verified and ckpt.arch == DRAFT
    assert ckpt.spec.to_dict() == {**spec.to_dict(), "arch": DRAFT}  # the policy's preprocessing
    assert ckpt.meta["policy_sha256"] == file_sha256(policy) and ckpt.meta["trained"] is True
    model = ckpt.build_model()
    assert not model.training
    bn = model.features.convbn2.block1.bn
    assert int(bn.num_batches_tracked) == 2 and float(bn.running_mean.abs().sum()) > 0  # trained stats
    result = export_onnx(r.output, tmp_path / "draft.onnx", parity_batch=2)
    assert result.parity.ok
    dspec, info = read_spec(result.path)
    assert dspec == ckpt.spec and info["precision"] == "fp32" and info["arch"] == DRAFT


# -- refusals ----------------------------------------------------------------------------------
def test_an_arch_of_another_geometry_is_refused(policy: Path, tmp_path: Path) -> None:
    with pytest.raises(EdgeqError) as e:
        distill(policy, "fcn-80-3l", tmp_path / "d.pt", FAST, states=_scenes())
    msg = str(e.value)
    assert "arch 'fcn-80-3l' does not fit policy 'policy.onnx'" in msg and "input size 80 vs 160" in msg
    assert "fcn-160-4l-w4" in msg and "fcn-80-3l," not in msg and "\n" not in msg
    int8 = Path(shutil.copy(FIXTURES / "tiny-160.int8.onnx", tmp_path / "p.int8.onnx"))
    with pytest.raises(EdgeqError, match="expected the fp32 ONNX file"):
        distill(int8, DRAFT, tmp_path / "d.pt", FAST, states=_scenes())
    assert not list(tmp_path.glob("d.*"))


@pytest.mark.parametrize("seed", [HELDOUT_OFFSET, HELDOUT_OFFSET + 7, COMPARE_OFFSET, COMPARE_OFFSET + 1])
def test_held_out_streams_are_never_trained_on(policy: Path, tmp_path: Path, seed: int) -> None:
    options = DistillOptions(**{**vars(FAST), "seed": seed})
    with pytest.raises(EdgeqError, match="never trained on"):
        options.check()
    with pytest.raises(EdgeqError, match="never trained on"):  # before any rollout
        training_states(policy, options)
    held = _scenes()
    held.meta = {"seed": seed}
    with pytest.raises(EdgeqError, match="never trained on"):
        distill(policy, DRAFT, tmp_path / "d.pt", FAST, states=held)
    held.meta = {"seed": 0, "per_scene": 2}
    with pytest.raises(EdgeqError, match="held-out sampling"):
        distill(policy, DRAFT, tmp_path / "d.pt", FAST, states=held)
    assert not list(tmp_path.glob("d.*")) and not (tmp_path / "policy-states").exists()


def _plant_calibration_states(policy: Path, seed: int = 0) -> PolicyStates:
    """The cache `edgeq calibrate` leaves for its stream of ``seed`` (whole episodes), holding the
    4 fixture scenes as one episode each: what distill must read instead of rolling out."""
    s = _scenes()
    meta = {
        "model": str(policy),
        "model_sha256": file_sha256(policy),
        "seed": seed,
        "count": 4,
        "scenes": 4,
        "scene_kind": "random",
        "num_objects": 10,
        "backend": "ort-fp32",
        "sampling": "scenes",
        "per_scene": None,
        "scene_sizes": [1, 1, 1, 1],
        "episodes": 4,
    }
    states = PolicyStates(s.colors, s.depths, "planted", meta)
    save_cache(states, scene_cache_file(policy, seed, "random", None))
    return states


def test_training_states_are_calibrates_cache(policy: Path) -> None:
    planted = _plant_calibration_states(policy)
    got = training_states(policy, DistillOptions(images=3))
    assert np.array_equal(got.colors, planted.colors[:3]) and got.meta["seed"] == 0


# -- the command -------------------------------------------------------------------------------
def test_cli_distills_and_refuses_bad_input_in_one_line(run_cli, policy: Path, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _plant_calibration_states(policy)
    out = tmp_path / "draft.pt"
    base = ["distill", policy, "--arch", DRAFT, "-o", out, "--images", "4", "--epochs", "1", "--threads", "1"]
    code, stdout, err = run_cli(base + ["--no-progress", "--json", "-"])
    assert code == 0, err
    data = json.loads(stdout)
    assert data["output"] == str(out) and data["train_states"] == 3 and len(data["history"]) == 1
    assert checkpoint.load(out).arch == DRAFT
    for extra, words in (
        ([], "exists; distill does not write over a draft"),
        (["--resume"], "--resume: '"),
        (["--images", "0"], "--images 0 is not accepted; expected a whole number 1 .. 100,000"),
        (["--epochs", "100000"], "--epochs 100000 is not accepted"),
        (["--seed", str(HELDOUT_OFFSET)], f"--seed {HELDOUT_OFFSET} is not accepted for training"),
        (["--seed", "-1"], "--seed -1 is not accepted"),
        (["--loss", "huber"], "loss 'huber'"),
        (["--lr", "nan"], "--lr nan is not accepted"),
        (["--top-tau", "0"], "--top-tau 0.0 is not accepted"),
        (["--threads", "0"], "--threads 0 is not accepted"),
        (["--scenes", "indoor"], "'indoor'"),
        (["--arch", "fcn-80-3l"], "input size 80 vs 160"),
        (["--arch", "fcn-160-4k"], "did you mean 'fcn-160-4l'"),
    ):
        code, stdout, err = run_cli(base + extra)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (extra, err)
        assert words in lines[0], (extra, lines[0])
    code, _, err = run_cli(["distill", tmp_path / "nope.onnx", "--arch", DRAFT, "-o", tmp_path / "x.pt"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "nope.onnx" in err
