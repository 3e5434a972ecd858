"""A few real iterations in the simulator: checkpoint, VPG-format logs, resume after a crash."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from decisions import assert_same_or_tied

from edgeq.errors import EdgeqError
from edgeq.models import checkpoint
from edgeq.train import TrainConfig, read_heightmap, read_log, train

pytest.importorskip("pybullet")

CONFIG = TrainConfig(
    arch="fcn-80-5l",
    iterations=4,
    num_objects=3,
    bn_init_scenes=1,
    checkpoint_every=2,
    snapshot_every=2,
    log_every=1,
    seed=3,
)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("run") / "fcn-80-5l-s3"
    r = train(CONFIG, run_dir, progress=False)
    assert r.iterations == 4 and r.new_iterations == 4 and r.checkpoint.is_file()
    return run_dir


def test_checkpoint_and_logs(run: Path) -> None:
    ckpt = checkpoint.load(run / "models" / "latest.pt")
    assert ckpt.arch == "fcn-80-5l" and ckpt.meta["iteration"] == 4 and ckpt.meta["seed"] == 3
    assert ckpt.meta["config"]["num_objects"] == 3 and "grasp_success" in ckpt.meta
    assert (run / "models" / "snapshot-000002.pt").is_file()
    ckpt.build_model()  # strict load
    actions = read_log(run, "executed-action")
    assert actions.shape == (4, 4)
    assert set(actions[:, 0]) <= {0, 1} and np.all((actions[:, 1] >= 0) & (actions[:, 1] < 16))
    assert np.all((actions[:, 2:] >= 0) & (actions[:, 2:] < 224))
    for name in ("reward-value", "label-value", "predicted-value", "is-exploit"):
        assert read_log(run, name).shape == (4, 1)
    events = np.concatenate([read_log(run, "grasp-success"), read_log(run, "push-success")])
    assert sorted(events[:, 0]) == [0, 1, 2, 3]  # one success row per action, under its primitive
    assert (run / "training.png").stat().st_size > 1000 and (run / "progress.log").is_file()


def test_heightmaps_in_vpg_encoding(run: Path) -> None:
    color_path = run / "data" / "color-heightmaps" / "000000.0.color.png"
    depth_path = run / "data" / "depth-heightmaps" / "000000.0.depth.png"
    bgr = cv2.imread(str(color_path), cv2.IMREAD_UNCHANGED)
    raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    assert bgr.shape == (224, 224, 3) and bgr.dtype == np.uint8
    assert raw.shape == (224, 224) and raw.dtype == np.uint16 and raw.max() > 1000  # metres * 100000
    color, depth = read_heightmap(color_path, depth_path)
    np.testing.assert_array_equal(color, bgr[:, :, ::-1])
    assert np.allclose(depth, raw / 100000.0)
    for i in range(4):
        assert (run / "data" / "color-heightmaps" / f"{i:06d}.0.color.png").is_file()
    assert np.loadtxt(run / "info" / "heightmap-boundaries.txt").shape == (3, 2)
    assert float(np.loadtxt(run / "info" / "heightmap-resolution.txt")) == 0.002
    assert np.loadtxt(run / "info" / "camera-intrinsics.txt").shape == (3, 3)
    assert np.loadtxt(run / "info" / "camera-pose.txt").shape == (4, 4)


def test_resume_after_interruption(run: Path) -> None:
    # A crash after the last checkpoint leaves extra log rows behind: resume cuts them back.
    for name in ("executed-action", "reward-value", "label-value", "predicted-value", "is-exploit"):
        with open(run / "transitions" / f"{name}.log.txt", "a") as f:
            f.write("9 9 9 9\n" if name == "executed-action" else "9\n")
    r = train(CONFIG.replace(iterations=6), run, resume=True, progress=False)
    assert r.iterations == 6 and r.new_iterations == 2
    actions = read_log(run, "executed-action")
    assert actions.shape == (6, 4) and not np.any(actions == 9)
    state = torch.load(run / "models" / "resume.pt", weights_only=True)
    assert state["iteration"] == 6 and len(state["replay"]["columns"]["iteration"]) == 6
    assert state["replay"]["columns"]["iteration"] == list(range(6))
    assert checkpoint.load(run / "models" / "latest.pt").meta["iteration"] == 6


def test_refusals(run: Path, tmp_path: Path) -> None:
    with pytest.raises(EdgeqError, match="already holds a training run"):
        train(CONFIG, run, progress=False)
    with pytest.raises(EdgeqError, match="seed 4 \\(run has 3\\)"):
        train(CONFIG.replace(seed=4, iterations=8), run, resume=True, progress=False)
    with pytest.raises(EdgeqError, match="no config.json"):
        train(CONFIG, tmp_path / "empty", resume=True, progress=False)


def test_calibration_reader_reads_the_run(run: Path) -> None:
    """`edgeq calibrate --data RUN` reads the training states straight from the run folder."""
    readers = pytest.importorskip("edgeq.data.readers")
    source = readers.open_source(run)
    assert len(source) >= 4
    color, depth = source[0]
    want_c, want_d = read_heightmap(
        run / "data" / "color-heightmaps" / "000000.0.color.png",
        run / "data" / "depth-heightmaps" / "000000.0.depth.png",
    )
    np.testing.assert_array_equal(color, want_c)
    np.testing.assert_allclose(depth, want_d, atol=1e-7)


def test_ship_into_zoo(run: Path, tmp_path: Path, run_cli) -> None:
    code, out, _ = run_cli(["train-ship", run, "--to", tmp_path / "zoo", "--machine", "test box"])
    assert code == 0, out
    shipped = checkpoint.load(tmp_path / "zoo" / "fcn-80-5l.pt")
    latest = checkpoint.load(run / "models" / "latest.pt")
    assert shipped.sha256 == latest.sha256
    readme = (tmp_path / "zoo" / "README.md").read_text()
    it = latest.meta["iteration"]
    assert "--seed 3 --objects 3" in readme and f"| iterations | {it} " in readme and "test box" in readme
    assert shipped.sha256 in readme and (tmp_path / "zoo" / "training.png").stat().st_size > 1000
    code, _, err = run_cli(["train-ship", run, "--checkpoint", tmp_path / "none.pt", "--to", tmp_path / "z2"])
    assert code == 2 and "does not exist" in err


def test_runtime_takes_the_trainers_greedy_action(run: Path) -> None:
    """The deployed runtime on the written checkpoint decides exactly as the trainer's greedy step."""
    runtime = pytest.importorskip("edgeq.runtime")
    from edgeq.train.qlearning import QLearner, choose_action

    path = run / "models" / "latest.pt"
    ckpt = checkpoint.load(path)
    learner = QLearner(TrainConfig(arch=ckpt.arch), ckpt.spec, ckpt.build_model())
    color, depth = read_heightmap(
        run / "data" / "color-heightmaps" / "000001.0.color.png",
        run / "data" / "depth-heightmaps" / "000001.0.depth.png",
    )
    mine = choose_action(learner.post, learner.coarse(learner.inputs(color, depth)), depth)
    with runtime.Runtime(path, backend="torch") as rt:
        theirs = rt.step(color, depth, previous=None)
        q = rt.last_q
    # the same torch net on the same machine: the two paths differ only in operation order
    assert_same_or_tied(mine.key(), q, 1e-5)
    assert abs(mine.q - theirs.q) < 1e-4


def test_vpg_scheme_one_forward_gives_label_and_next_action(tmp_path: Path) -> None:
    """target_network=False (VPG): the forward on s' before the update gives the label's future
    value and the next greedy action, so label[t] = r[t] + gamma * Q(s', a[t+1]) unless the
    second-best rule applied at t+1."""
    cfg = CONFIG.replace(
        iterations=6,
        target_network=False,
        replay_refresh_targets=False,
        epsilon_start=0.0,
        epsilon_min=0.0,
        checkpoint_every=6,
        snapshot_every=0,
    )
    from edgeq.train import qlearning

    calls = []
    original = qlearning.QLearner.coarse

    def counting(self, batch, target=False):  # type: ignore[no-untyped-def]
        calls.append(target)
        return original(self, batch, target)

    qlearning.QLearner.coarse = counting  # type: ignore[method-assign]
    try:
        train(cfg, tmp_path / "vpg", progress=False)
    finally:
        qlearning.QLearner.coarse = original  # type: ignore[method-assign]
    label, reward = (
        read_log(tmp_path / "vpg", "label-value")[:, 0],
        read_log(tmp_path / "vpg", "reward-value")[:, 0],
    )
    predicted = read_log(tmp_path / "vpg", "predicted-value")[:, 0]
    resets = set(read_log(tmp_path / "vpg", "clearance").reshape(-1).astype(int).tolist())
    pairs = [t for t in range(5) if t not in resets]
    assert pairs
    future = [(label[t] - reward[t]) / cfg.gamma for t in pairs]
    nxt = [predicted[t + 1] for t in pairs]
    # the next greedy action is the max (or the second best, where the max would repeat the last action)
    assert all(q <= f + 1e-4 for q, f in zip(nxt, future))
    assert any(abs(q - f) < 1e-4 for q, f in zip(nxt, future))
    assert not any(calls)  # the target network is never run
    assert len(calls) <= 6 + 1 + len(resets)  # one forward per iteration (+ the first state, + new scenes)


@pytest.mark.parametrize("share", [0.0, 1.0])
def test_packed_share_picks_the_scene_kind(tmp_path: Path, share: float) -> None:
    """packed_share 1: every scene is SimEnv.reset_packed of the scene's seed; 0: VPG's drop."""
    from edgeq.sim import SimEnv, spawn_scale_at
    from edgeq.train.trainer import _Run, scene_seed

    cfg = CONFIG.replace(packed_share=share, num_objects=6)
    run = _Run(cfg, tmp_path / "run", resume=False)
    run.episode = 2
    color, _ = run.new_scene(0)
    with SimEnv(seed=0) as ref:
        if share:
            ref.reset_packed(num_objects=6, seed=scene_seed(cfg.seed, 2))
        else:
            ref.reset(
                num_objects=6,
                spawn_scale=spawn_scale_at(
                    0, cfg.spawn_schedule_iterations, cfg.spawn_scale_start, cfg.spawn_scale_end
                ),
                seed=scene_seed(cfg.seed, 2),
            )
        np.testing.assert_array_equal(color, ref.heightmap()[0])
    run.env.close()
