"""Reference trainer: the AllocNet paper's network and losses on allocgen shards (PyTorch, CPU or GPU).

    python examples/train_allocnet.py data/demo --epochs 100          # checkpoint: data/demo/allocnet.pt

It reads the shards only through `storage.ShardDataset(layout="allocnet")` (stacked_hpolys (F_max,4,M_max),
stacked_state (9,2), traj_times, stop_tokens, segment_mask, face_mask, tile) and splits them with
`storage.split_by_tile` (no map point in two splits; `--protocol paper`: train on sim+forest, test on
urban/indoor), so it is the acceptance test of the data contract: nothing is derived from raw fields.

Network (paper, "Network architecture"): a corridor encoder over the padded F_max x 4 x M_max tensor
(1x1 convolutions over each face row, max-pooled over the faces in use, per polytope), a state encoder of
the start/goal state, and the LSTM output module (hidden 256, one layer) run over the M_max polytopes,
whose head gives each piece's time through Softplus (t* > 0) and its stop token (a logit).

Losses (paper, "Loss functions"), Table I weights w_F 1200, w_t 17.5, w_S 20, lambda_p 5, alpha 0.5:
  l_F = w_F ||t_ref - t*||^2 + w_t 1^T t*     (the reference-time form, over the M real pieces)
  l_T = BCE(s, s_ref) + lambda_p (l_PEP + l_LEP),   l = l_F + w_S l_T
The paper's l_PEP / l_LEP count indicators (s_i > alpha and s_ref_i < alpha; s_i < alpha and
s_ref_i > alpha): they have no gradient. They are reported as written ("pep", "lep": mean counts per
sample); the loss that is minimised uses their expected counts under the predicted token probabilities
p_i = sigmoid(logit_i - logit(alpha)): soft_PEP = sum_i (1 - s_ref_i) p_i, soft_LEP = sum_i s_ref_i (1 - p_i).

One line per epoch: train and validation loss, validation segment-count accuracy (predicted M = first
piece whose token exceeds alpha), and per test environment: loss, segment-count accuracy and the mean
relative error of the total time. The checkpoint (state dict, model settings, split tile ids, history)
reloads with `load_checkpoint`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing

from storage import ShardDataset, collate_batch, split_by_tile  # noqa: E402


@dataclass
class LossWeights:
    """Table I of the paper."""

    w_F: float = 1200.0
    w_t: float = 17.5
    w_S: float = 20.0
    lambda_p: float = 5.0
    alpha: float = 0.5  # token threshold


@dataclass
class ModelConfig:
    M_max: int
    F_max: int
    hidden: int = 256  # LSTM hidden size (paper)
    layers: int = 1  # LSTM layers (paper)
    face_features: int = 128
    state_features: int = 64


class AllocNet(nn.Module):
    """Corridor + state encoders and the LSTM output module (times through Softplus, stop-token logits)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.face_features
        # rows [nx, ny, nz, b] are the 4 input channels of an (F_max x M_max) image
        self.faces = nn.Sequential(nn.Conv2d(4, 64, 1), nn.ReLU(), nn.Conv2d(64, c, 1), nn.ReLU())
        self.corridor = nn.Sequential(nn.Linear(c * cfg.M_max, cfg.hidden), nn.ReLU())
        self.state = nn.Sequential(nn.Linear(18, cfg.state_features), nn.ReLU(),
                                   nn.Linear(cfg.state_features, cfg.state_features), nn.ReLU())
        self.context = nn.Sequential(nn.Linear(cfg.hidden + cfg.state_features, cfg.hidden), nn.ReLU())
        self.lstm = nn.LSTM(c + cfg.hidden, cfg.hidden, num_layers=cfg.layers, batch_first=True)
        self.head = nn.Linear(cfg.hidden, 2)
        self.softplus = nn.Softplus()

    def forward(self, stacked_hpolys: torch.Tensor, stacked_state: torch.Tensor,
                face_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,F_max,4,M_max), (B,9,2), (B,F_max,M_max) bool -> times (B,M_max) > 0, stop logits (B,M_max)."""
        B = stacked_hpolys.shape[0]
        x = self.faces(stacked_hpolys.permute(0, 2, 1, 3))  # (B, C, F_max, M_max)
        x = x.masked_fill(~face_mask[:, None], float("-inf")).amax(dim=2)  # max over the faces in use
        per_poly = torch.nan_to_num(x, neginf=0.0).transpose(1, 2)  # (B, M_max, C); padded polytopes -> 0
        ctx = self.context(torch.cat([self.corridor(per_poly.reshape(B, -1)), self.state(stacked_state.reshape(B, 18))], 1))
        seq = torch.cat([per_poly, ctx[:, None].expand(-1, self.cfg.M_max, -1)], dim=2)
        out, _ = self.lstm(seq)
        h = self.head(out)
        return self.softplus(h[..., 0]), h[..., 1]


def losses(times: torch.Tensor, logits: torch.Tensor, batch: dict[str, torch.Tensor], w: LossWeights
           ) -> dict[str, torch.Tensor]:
    """Per-sample loss terms (B,): l_F, l_T (with the differentiable PEP/LEP surrogate), the total, and the
    paper's indicator PEP/LEP counts (reported, not differentiated)."""
    mask = batch["segment_mask"].to(times.dtype)
    s_ref = batch["stop_tokens"]
    l_F = w.w_F * (((batch["traj_times"] - times) ** 2) * mask).sum(1) + w.w_t * (times * mask).sum(1)
    bce = nn.functional.binary_cross_entropy_with_logits(logits, s_ref, reduction="none").mean(1)
    p = torch.sigmoid(logits - math.log(w.alpha / (1 - w.alpha)))  # P(token > alpha)
    soft_pep = ((1 - s_ref) * p).sum(1)
    soft_lep = (s_ref * (1 - p)).sum(1)
    l_T = bce + w.lambda_p * (soft_pep + soft_lep)
    with torch.no_grad():
        s = torch.sigmoid(logits)
        pep = ((s > w.alpha) & (s_ref < w.alpha)).sum(1).to(times.dtype)
        lep = ((s < w.alpha) & (s_ref > w.alpha)).sum(1).to(times.dtype)
    return {"loss": l_F + w.w_S * l_T, "l_F": l_F, "l_T": l_T, "pep": pep, "lep": lep}


def predicted_segments(logits: torch.Tensor, alpha: float) -> torch.Tensor:
    """M predicted by the stop tokens: 1 + the first piece whose token exceeds alpha (M_max if none)."""
    over = torch.sigmoid(logits) > alpha
    M_max = logits.shape[1]
    first = torch.where(over.any(1), over.to(torch.int64).argmax(1), torch.full_like(over[:, 0], M_max - 1, dtype=torch.int64))
    return first + 1


def evaluate(model: AllocNet, loader: DataLoader, w: LossWeights, environments: list[str], device: str
             ) -> dict[str, dict[str, float]]:
    """Mean loss, segment-count accuracy, PEP/LEP and relative total-time error, overall ("all") and per
    environment of the samples' tiles."""
    sums: dict[str, dict[str, float]] = {}
    model.eval()
    with torch.no_grad():
        for batch in loader:
            batch = {k: v.to(device) for k, v in batch.items()}
            times, logits = model(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])
            terms = losses(times, logits, batch, w)
            mask = batch["segment_mask"].to(times.dtype)
            ref_total = (batch["traj_times"] * mask).sum(1)
            M_hat = predicted_segments(logits, w.alpha)
            pred_total = (times * (torch.arange(times.shape[1], device=device)[None] < M_hat[:, None])).sum(1)
            per = {"loss": terms["loss"], "seg_acc": (M_hat == batch["n_segments"]).to(times.dtype),
                   "pep": terms["pep"], "lep": terms["lep"], "time_err": (pred_total - ref_total).abs() / ref_total}
            envs = np.array(environments, dtype=object)[batch["tile"].cpu().numpy()]
            for key in ["all", *sorted(set(envs.tolist()))]:
                sel = torch.from_numpy(envs == key).to(device) if key != "all" else torch.ones_like(ref_total, dtype=torch.bool)
                acc = sums.setdefault(key, {"n": 0.0})
                acc["n"] += float(sel.sum())
                for k, v in per.items():
                    acc[k] = acc.get(k, 0.0) + float(v[sel].sum())
    return {env: {k: (v / acc["n"] if k != "n" else v) for k, v in acc.items()} for env, acc in sums.items() if acc["n"]}


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[AllocNet, dict[str, Any]]:
    """The trained model (eval mode) and the checkpoint's record."""
    ckpt = torch.load(path, map_location=device, weights_only=False)
    model = AllocNet(ModelConfig(**ckpt["model_config"])).to(device)
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def _loader(ds: ShardDataset, batch_size: int, workers: int, shuffle: bool, seed: int) -> DataLoader:
    g = torch.Generator().manual_seed(seed)
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=workers, collate_fn=collate_batch,
                      generator=g, persistent_workers=workers > 0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", help="dataset folder (manifest.json + shards/)")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, default=0, help="split and initialisation seed")
    p.add_argument("--protocol", choices=["random", "paper"], default="random",
                   help="random: every environment 0.8/0.1/0.1; paper: train sim+forest (0.9/0.1), test urban+indoor")
    p.add_argument("--out", help="checkpoint file (default: DATASET/allocnet.pt)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; 1 on a busy machine)")
    for f, default in asdict(LossWeights()).items():
        p.add_argument(f"--{f.replace('_', '-')}", dest=f, type=float, default=default, help=f"loss weight (Table I: {default})")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    w = LossWeights(**{f: getattr(args, f) for f in asdict(LossWeights())})
    try:
        ds = ShardDataset(args.dataset, layout="allocnet")
        train, val, test = split_by_tile(ds, seed=args.seed, protocol=args.protocol)
    except (OSError, ValueError) as exc:
        print(f"train_allocnet: {args.dataset}: {exc}", file=sys.stderr)
        return 2
    envs = ds.tile_environments
    print(f"{args.dataset}: {len(ds)} samples, M_max {ds.M_max}, F_max {ds.F_max}; split ({args.protocol}) "
          f"train {len(train)} / val {len(val)} / test {len(test)} samples", flush=True)
    cfg = ModelConfig(M_max=ds.M_max, F_max=ds.F_max)
    model = AllocNet(cfg).to(args.device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    train_dl = _loader(train, args.batch_size, args.workers, True, args.seed)
    val_dl = _loader(val, args.batch_size, args.workers, False, args.seed)
    test_dl = _loader(test, args.batch_size, args.workers, False, args.seed)
    history: list[dict[str, Any]] = []
    out = Path(args.out) if args.out else Path(args.dataset) / "allocnet.pt"
    for epoch in range(1, args.epochs + 1):
        t0 = time.perf_counter()
        model.train()
        total, n = 0.0, 0
        for batch in train_dl:
            batch = {k: v.to(args.device) for k, v in batch.items()}
            times, logits = model(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])
            loss = losses(times, logits, batch, w)["loss"].mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(times)
            n += len(times)
        v = evaluate(model, val_dl, w, envs, args.device).get("all", {})
        te = evaluate(model, test_dl, w, envs, args.device)
        rec = {"epoch": epoch, "train_loss": total / max(n, 1), "val_loss": v.get("loss", float("nan")),
               "val_seg_acc": v.get("seg_acc", float("nan")), "test": te}
        history.append(rec)
        per_env = " ".join(f"{e}: loss {m['loss']:.2f} seg_acc {m['seg_acc']:.2f} time_err {m['time_err']:.3f} (n={m['n']:.0f})"
                           for e, m in te.items() if e != "all")
        print(f"epoch {epoch}/{args.epochs} train_loss {rec['train_loss']:.3f} val_loss {rec['val_loss']:.3f} "
              f"val_seg_acc {rec['val_seg_acc']:.3f} | test {per_env} [{time.perf_counter() - t0:.1f}s]", flush=True)
        torch.save({"state_dict": model.state_dict(), "model_config": asdict(cfg), "loss_weights": asdict(w),
                    "epoch": epoch, "history": history, "dataset": str(args.dataset), "protocol": args.protocol,
                    "seed": args.seed,
                    "splits": {name: sorted({ds.tile_ids[t] for t in part.sample_tiles().tolist()})
                               for name, part in zip(("train", "val", "test"), (train, val, test))}}, out)
    print(f"checkpoint: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
