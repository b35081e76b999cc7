"""examples/train_allocnet.py, the acceptance test of the data contract: a short CPU run on real shards
(written by storage.shard) trains, prints one line per epoch, and leaves a checkpoint that reloads."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from allocgen.storage import ShardDataset, collate_batch, split_by_tile
from synthetic import make_dataset

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "examples" / "train_allocnet.py"


def _trainer():
    if "train_allocnet" not in sys.modules:
        spec = importlib.util.spec_from_file_location("train_allocnet", SCRIPT)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["train_allocnet"] = mod  # dataclasses look their module up
        spec.loader.exec_module(mod)
    return sys.modules["train_allocnet"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("train") / "ds"
    make_dataset(folder, n_shards=4, n_tiles=3, per_tile=20, M_max=5, F_max=16, seed=2)
    return folder


def test_short_run_trains_and_the_checkpoint_reloads(dataset: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "allocnet.pt"
    r = subprocess.run([sys.executable, str(SCRIPT), str(dataset), "--epochs", "6", "--batch-size", "16",
                        "--workers", "2", "--threads", "1", "--protocol", "paper", "--out", str(ckpt),
                        "--loss", "supervised"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("epoch ")]
    assert len(lines) == 6
    pat = re.compile(r"train_loss ([\d.]+) val_loss ([\d.]+) val_seg_acc ([\d.]+) \| test (urban: .*) (indoor: .*) \[")
    parsed = [pat.search(ln) for ln in lines]
    assert all(parsed), lines
    train = [float(m.group(1)) for m in parsed]
    assert train[-1] < 0.9 * train[0], train  # the loss falls
    for m in parsed:
        for env in (m.group(4), m.group(5)):
            assert re.search(r"loss [\d.]+ seg_acc [\d.]+ time_err [\d.]+ \(n=\d+\)", env)
    mod = _trainer()
    model, rec = mod.load_checkpoint(ckpt)
    assert rec["epochs"] == 6 and [h["train_loss"] for h in rec["history"]] == pytest.approx(train, rel=1e-3)
    val = [h["val_loss"] for h in rec["history"]]
    assert rec["epoch"] == rec["best_epoch"] == 1 + int(np.argmin(val))  # the best epoch's weights, not the last
    # the paper's protocol: test tiles are urban/indoor, never seen in training
    ds = ShardDataset(dataset, layout="allocnet")
    env = dict(zip(ds.tile_ids, ds.tile_environments))
    assert {env[t] for t in rec["splits"]["test"]} == {"urban", "indoor"}
    assert {env[t] for t in rec["splits"]["train"] + rec["splits"]["val"]} <= {"sim", "forest"}
    # the reloaded model predicts what the saved one did: same weights, positive times
    batch = collate_batch(ds.__getitems__(list(range(8))))
    times, logits = model(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])
    again, _ = mod.load_checkpoint(ckpt)
    assert torch.equal(again(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])[0], times)
    assert times.shape == (8, 5) and bool((times > 0).all()) and logits.shape == (8, 5)


def test_losses_are_the_papers(dataset: Path) -> None:
    """l_F, BCE and the indicator PEP/LEP on a hand-made case; the surrogate has gradients, the counts none."""
    mod = _trainer()
    w = mod.LossWeights()
    assert (w.w_F, w.w_t, w.w_S, w.lambda_p) == (1200.0, 17.5, 20.0, 5.0)
    batch = {"traj_times": torch.tensor([[1.0, 2.0, 0.0]]), "segment_mask": torch.tensor([[True, True, False]]),
             "stop_tokens": torch.tensor([[0.0, 1.0, 1.0]])}
    times = torch.tensor([[1.5, 2.0, 9.0]], requires_grad=True)
    logits = torch.tensor([[2.0, -2.0, 3.0]], requires_grad=True)  # token 0 ends early (PEP), token 1 late (LEP)
    t = mod.losses(times, logits, batch, w)
    assert float(t["l_F"].detach()) == pytest.approx(1200 * 0.25 + 17.5 * 3.5)  # padded piece 2 counts in neither term
    assert float(t["pep"]) == 1 and float(t["lep"]) == 1
    t["loss"].sum().backward()
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0
    assert mod.predicted_segments(torch.tensor([[-1.0, 1.0, 2.0], [-1.0, -1.0, -1.0]]), 0.5).tolist() == [2, 3]
    # what the trainer reads is what split_by_tile and the reader give (no raw field recomputed)
    ds = ShardDataset(dataset, layout="allocnet")
    train, val, test = split_by_tile(ds, protocol="paper")
    assert len(train) and len(val) and len(test)


def test_an_empty_split_is_refused_naming_the_option_that_accepts_it(tmp_path: Path, capsys) -> None:
    """The refusal told the user to pass `allow_empty=True`, which the command line did not offer: now it
    names `--allow-empty`, and that option trains with the empty split (here the paper's test split)."""
    folder = tmp_path / "ds"
    make_dataset(folder, n_shards=2, n_tiles=2, per_tile=4, M_max=5, F_max=16, environments=("sim",))
    mod = _trainer()
    argv = [str(folder), "--epochs", "1", "--batch-size", "8", "--workers", "0", "--threads", "1",
            "--protocol", "paper", "--out", str(tmp_path / "m.pt")]
    assert mod.main(argv) == 2
    err = capsys.readouterr().err
    assert "--allow-empty" in err and "allow_empty=True" not in err, err
    with pytest.warns(UserWarning, match="would be empty"):
        assert mod.main([*argv, "--allow-empty"]) == 0
    assert "epoch 1/1" in capsys.readouterr().out and (tmp_path / "m.pt").is_file()
# ---- the paper's QP loss, best epoch and predictions, on a real build (real corridors and labels) ----------
BUILD = """\
name: trainer
seed: 4
sources:
  - {kind: random, name: sim, n_tiles: 5}
queries: {per_tile: 8}
corridor: {max_segments: 5, max_faces: 50}
shards: {tiles_per_shard: 5}
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from allocgen.pipeline.cli import main

    root = tmp_path_factory.mktemp("built")
    (root / "wf.yaml").write_text(BUILD)
    assert main(["build", str(root / "wf.yaml"), "--out", str(root / "ds"), "--quiet", "--workers", "1"]) == 0
    return root / "ds"


def test_qp_layer_gradient_agrees_with_finite_differences_of_the_qp_objective(built: Path) -> None:
    """d objective / d times of the implicit layer (OSQP adjoint through the matrices Q(t), A(t)) vs central
    differences of the project's own fixed-time QP (pipeline.qp.fixed_time_qp, tight tolerance), and its value vs
    that QP's, on real corridors at 1.1 x their reference times; and the autograd Function passes it on."""
    from allocgen.pipeline.qp import OSQPSettings, QPProblem, fixed_time_qp

    mod = _trainer()
    ds = ShardDataset(built, layout="allocnet")
    qs = mod.QPSettings.of_dataset(ds)
    batch = collate_batch(ds.__getitems__(list(range(0, len(ds), max(1, len(ds) // 6)))[:6]))
    cors = mod.batch_corridors(batch, ds.kappa)
    tight = OSQPSettings(eps=1e-10, max_iter=40000)

    def objective(c, dt: np.ndarray) -> float:
        r = fixed_time_qp(QPProblem.of(c.hpolys, c.start, c.goal, dt, qs.kappa, qs.v_max, qs.a_max, qs.j_max, qs.n_res),
                          settings=tight)
        return r.effort + qs.w_t * float(dt.sum()) if r.feasible else float("nan")

    checked = 0
    for b, c in enumerate(cors):
        M = len(c.hpolys)
        dt = batch["traj_times"][b, :M].double().numpy() * 1.1
        r = mod.qp_value_and_grad(c, dt, qs)
        ref = objective(c, dt)
        if not (r.ok and np.isfinite(ref)):
            continue
        assert r.objective == pytest.approx(ref, rel=1e-5)
        fd = []
        for i in range(M):
            h = 1e-4 * dt[i]
            up, down = dt.copy(), dt.copy()
            up[i] += h
            down[i] -= h
            fd.append((objective(c, up) - objective(c, down)) / (2 * h))
        assert r.grad == pytest.approx(np.array(fd), rel=2e-3, abs=2e-3), (r.grad, fd)
        assert np.abs(r.grad - qs.w_t).max() > 0.1  # the effort's part is not zero: the check can fail
        checked += 1
    assert checked >= 3
    times = (batch["traj_times"].double() * 1.1).requires_grad_(True)
    effort, ok = mod.QPEffort.apply(times, cors, qs)
    effort[ok].sum().backward()
    b = int(np.flatnonzero(ok.numpy())[0])
    M = len(cors[b].hpolys)
    want = mod.qp_value_and_grad(cors[b], times.detach()[b, :M].numpy(), qs).grad - qs.w_t
    assert times.grad[b, :M].numpy() == pytest.approx(want, rel=1e-9)
    assert float(times.grad[b, M:].abs().sum()) == 0.0


@pytest.mark.parametrize("loss", ["supervised", "qp"])
def test_an_epoch_of_each_loss_keeps_the_best_epoch_and_predictions_are_what_the_scorer_reads(
        built: Path, tmp_path: Path, loss: str) -> None:
    from allocgen.pipeline.evaluate import score_file
    from allocgen.storage.predictions import read_predictions

    mod = _trainer()
    ckpt = tmp_path / "m.pt"
    assert mod.main([str(built), "--epochs", "3", "--batch-size", "16", "--workers", "0", "--threads", "1",
                     "--loss", loss, "--out", str(ckpt), "--lr", "3e-3", "--allow-empty"]) == 0
    model, rec = mod.load_checkpoint(ckpt)
    val = [h["val_loss"] for h in rec["history"]]
    assert rec["loss"] == loss and len(val) == 3 and rec["epoch"] == 1 + int(np.argmin(val))
    if loss == "qp":
        assert all(h["train_qp_solvable"] > 0 for h in rec["history"])  # the QP term was used
    # the saved weights are the best epoch's: their val loss is the recorded minimum
    ds = ShardDataset(built, layout="allocnet")
    _, vsplit, _ = split_by_tile(ds, seed=rec["seed"], protocol=rec["protocol"], allow_empty=True)
    qs = mod.QPSettings.of_dataset(ds)
    fn = (lambda t, lg, b, w: mod.qp_losses(t, lg, b, w, qs, ds.kappa, with_grad=False)) if loss == "qp" else None
    got = mod.evaluate(model, mod._loader(vsplit, 16, 0, False, 0), mod.LossWeights(), ds.tile_environments, "cpu", fn)
    assert got["all"]["loss"] == pytest.approx(min(val), rel=1e-4)
    # --evaluate: every sample's times, zero after the predicted count, in the scorer's format
    pred = tmp_path / "m.predictions.npz"
    assert mod.main([str(built), "--evaluate", str(ckpt), "--predictions", str(pred)]) == 0
    p = read_predictions(pred, max_segments=ds.M_max)
    assert len(p.keys) == len(ds) and p.times.shape == (len(ds), ds.M_max) and len(set(p.keys)) == len(ds)
    assert all(k.startswith("sim-") for k in p.keys)
    assert np.all((p.times > 0) == (np.arange(ds.M_max)[None] < p.n_segments[:, None]))
    assert p.inference_ms is not None and np.all(p.inference_ms > 0)
    info = json.loads(Path(str(pred) + ".json").read_text())
    assert info["n"] == len(ds) and info["inference_cpu_ms_per_problem"] > 0
    rep = score_file(built, pred, split="test")
    assert rep.overall.n == len(split_by_tile(ds, protocol="random", allow_empty=True)[2])
