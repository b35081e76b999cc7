"""examples/train_allocnet.py, the acceptance test of the data contract: a short CPU run on real shards
(written by storage.shard) trains, prints one line per epoch, and leaves a checkpoint that reloads."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from storage import ShardDataset, collate_batch, split_by_tile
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
                        "--workers", "2", "--threads", "1", "--protocol", "paper", "--out", str(ckpt)],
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
    assert rec["epoch"] == 6 and [h["train_loss"] for h in rec["history"]] == pytest.approx(train, rel=1e-3)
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
