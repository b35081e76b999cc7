"""Reference trainer: the AllocNet paper's network and losses on allocgen shards (PyTorch, CPU or GPU).

    python examples/train_allocnet.py data/demo --epochs 100          # checkpoint: data/demo/allocnet.pt
    python examples/train_allocnet.py data/demo --loss supervised      # the reference-time loss only

It reads the shards only through `allocgen.ShardDataset(layout="allocnet")` (stacked_hpolys (F_max,4,M_max),
stacked_state (9,2), traj_times, stop_tokens, segment_mask, face_mask, tile) and splits them with
`allocgen.split_by_tile` (no map point in two splits; `--protocol paper`: train on sim+forest, test on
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

`--loss qp` (the default) is the paper's l_F: where the fixed-time QP (Problem 2, the project's own:
`allocgen.pipeline.qp.formulate` builds its matrices) with the predicted times is solvable, l_F = w_c * its
control effort + w_t 1^T t* (its objective for w_c = 1, the paper's equation; AllocNet's released code weighs
the effort 0.1 / path length), with the gradient through the QP; elsewhere the reference-time form above.
The gradient of the QP's optimum in the times goes through its matrices Q(t), A(t), bounds(t): OSQP's adjoint
derivatives (osqp >= 1.0, the solver the labels use) w.r.t. its data, chained with the data's derivatives in t
(central differences of `formulate`, smooth in t). `tests/bench/bench_qp_layer.py` measures it against the
value-function (envelope) gradient and qpth, with finite differences of the QP objective. `--loss supervised`
is the reference-time form only (no QP; fast).

One line per epoch: train and validation loss, validation segment-count accuracy (predicted M = first
piece whose token exceeds alpha), and per test environment: loss, segment-count accuracy and the mean
relative error of the total time. The checkpoint (state dict of the epoch with the lowest validation loss,
model settings, split tile ids, every epoch's record) reloads with `load_checkpoint` (weights_only).

    python examples/train_allocnet.py data/demo --evaluate data/demo/allocnet.pt   # predictions for the scorer
    allocgen evaluate data/demo --predictions data/demo/allocnet.predictions.npz

writes every sample's predicted times (zero after the predicted segment count) in the scorer's predictions
format, and the model's inference time per problem beside it (FILE.json), to add to the scorer's Comp. Time.
"""

from __future__ import annotations

import argparse
import json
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

from allocgen.storage import ShardDataset, collate_batch, split_by_tile  # noqa: E402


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


def evaluate(model: AllocNet, loader: DataLoader, w: LossWeights, environments: list[str], device: str,
             loss_fn: Any = None) -> dict[str, dict[str, float]]:
    """Mean loss, segment-count accuracy, PEP/LEP and relative total-time error, overall ("all") and per
    environment of the samples' tiles."""
    sums: dict[str, dict[str, float]] = {}
    model.eval()
    with torch.no_grad():
        for batch in loader:
            batch = {k: v.to(device) for k, v in batch.items()}
            times, logits = model(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])
            terms = (loss_fn or losses)(times, logits, batch, w)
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


# ---- the paper's QP implicit layer (loss "qp") -----------------------------------------------------
@dataclass(frozen=True)
class QPSettings:
    """The label settings of the shards (root attributes): what the fixed-time QP of a sample uses."""

    kappa: int
    v_max: float
    a_max: float
    j_max: float
    n_res: int
    w_t: float

    @classmethod
    def of_dataset(cls, ds: ShardDataset) -> QPSettings:
        import h5py

        with h5py.File(ds.paths[0], "r") as f:
            a = f.attrs
            return cls(int(a["kappa"]), float(a["v_max"]), float(a["a_max"]), float(a["j_max"]), int(a["n_res"]),
                       float(a["w_t"]))


@dataclass
class Corridor:
    """One sample's fixed-time QP inputs besides the times: its M polytopes (F_i,4) and boundary states (3,kappa)."""

    hpolys: list[np.ndarray]
    start: np.ndarray
    goal: np.ndarray


def batch_corridors(batch: dict[str, torch.Tensor], kappa: int) -> list[Corridor]:
    """The corridors of an allocnet-layout batch (stacked_hpolys (B,F_max,4,M_max) with face_mask, stacked_state
    (B,9,2) rows axis*3 + derivative, n_segments)."""
    hp = batch["stacked_hpolys"].detach().cpu().numpy().astype(np.float64)
    fmask = batch["face_mask"].cpu().numpy()
    st = batch["stacked_state"].detach().cpu().numpy().astype(np.float64)
    out = []
    for b in range(hp.shape[0]):
        M = int(batch["n_segments"][b])
        polys = [hp[b, :, :, j][fmask[b, :, j]] for j in range(M)]
        state = st[b].reshape(3, 3, 2)  # axis, derivative, start/goal
        start, goal = np.zeros((3, kappa)), np.zeros((3, kappa))
        start[:, :3], goal[:, :3] = state[:, :3, 0], state[:, :3, 1]
        out.append(Corridor(polys, start, goal))
    return out


@dataclass
class DenseQP:
    """Problem 2 of `allocgen.pipeline.qp.formulate` as one dense QP on z (an invertible affine map of its joint
    states): effort = 1/2 z'Pz + q'z + c0 subject to lo <= A z <= hi (rows with no variable dropped, unit rows)."""

    P: np.ndarray
    q: np.ndarray
    c0: float
    A: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    L: np.ndarray  # x = L^-T (z - w): the joint states of z
    w: np.ndarray

    def joint_states(self, z: np.ndarray) -> np.ndarray:
        return np.linalg.solve(self.L.T, z - self.w) if len(z) else z


def dense_qp(c: Corridor, dt: np.ndarray, s: QPSettings):
    """(Formulation, DenseQP) of the project's fixed-time QP at durations dt, or None when it cannot be formed
    (bad durations, a boundary state outside its polytope)."""
    from allocgen.pipeline.qp import QPProblem, QPResult, formulate

    fm = formulate(QPProblem.of(c.hpolys, c.start, c.goal, dt, s.kappa, s.v_max, s.a_max, s.j_max, s.n_res))
    if isinstance(fm, QPResult):
        return None
    M, k = len(c.hpolys), 3 * s.kappa
    nv = fm.nv
    keep = np.flatnonzero(~fm.const_rows)
    A = np.zeros((len(keep), nv))
    piece = fm.piece[keep]
    for side in (0, 1):  # row r spans the columns of joints piece[r] and piece[r]+1 (interior joints only)
        joint = piece + side
        rows = np.flatnonzero((joint >= 1) & (joint <= M - 1))
        cols = (joint[rows] - 1)[:, None] * k + np.arange(k)[None, :]
        A[rows[:, None], cols] = fm.blk[keep[rows], side * k:(side + 1) * k]
    lo, hi = fm.lo[keep], fm.hi[keep]
    G, g0 = fm.G, fm.g0
    if nv:
        # in z = L'x + L^-1 G'g0 (L L' = G'G, a smooth factor) the effort is |z|^2 + const: P = 2I, as pipeline.qp
        # conditions it (there with a QR), so OSQP converges as fast on short pieces
        try:
            L = np.linalg.cholesky(G.T @ G)
        except np.linalg.LinAlgError:
            return None
        w = np.linalg.solve(L, G.T @ g0)
        A = np.linalg.solve(L, A.T).T  # A L^-T
        shift = A @ w
        lo, hi = lo + shift, hi + shift
        c0 = float(g0 @ g0 - w @ w)
    else:
        L, w, c0 = np.zeros((0, 0)), np.zeros(0), float(g0 @ g0)
    norm = np.linalg.norm(A, axis=1)
    norm = np.where(norm > 0, norm, 1.0)
    return fm, DenseQP(2.0 * np.eye(nv), np.zeros(nv), c0, A / norm[:, None], lo / norm, hi / norm, L, w)


@dataclass
class QPValue:
    """The QP term of one sample: solvable (the solver converged and the project's direct check of every constraint
    passed), objective = effort + w_t * sum(dt), and d objective / d dt (M,)."""

    ok: bool
    objective: float
    effort: float
    grad: np.ndarray
    status: str


FD_REL = 1e-6  # relative step of the central differences of the QP's matrices in the durations


def qp_value_and_grad(c: Corridor, dt: np.ndarray, s: QPSettings, method: str = "osqp", grad: bool = True) -> QPValue:
    """The fixed-time QP at dt (the project's problem) and the gradient of its optimal objective in dt.

    The QP's data (P, q, A, l, u) depend on dt; d/d dt goes through them: the solver's derivatives w.r.t. the data
    (method "osqp": OSQP's adjoint derivatives of the solution, chained with the objective's own dependence on x and
    the data) times the data's derivatives in dt (central differences of `formulate`, a smooth function of dt:
    powers of the durations). method "envelope": the Lagrangian's partial derivatives at OSQP's primal-dual
    solution (the value-function sensitivity), as a cross-check."""
    import osqp
    from scipy import sparse

    from allocgen.pipeline.qp import Solution, recover

    dt = np.asarray(dt, np.float64)
    fail = QPValue(False, float("nan"), float("nan"), np.zeros(len(dt)), "")
    got = dense_qp(c, dt, s)
    if got is None:
        fail.status = "not_formed"
        return fail
    fm, d = got
    nv = d.P.shape[0]
    rows = np.zeros(0, np.int64)
    if nv:
        # constraint generation, as pipeline.qp solves it: OSQP sees the rows the unconstrained optimum violates or
        # nearly touches, then every row a round's solution violates, until none is: the full problem's optimum
        # (and, the other rows being inactive, the same derivatives)
        x = np.linalg.solve(d.P, -d.q)
        act = np.zeros(len(d.lo), bool)
        for _ in range(12):
            ax = d.A @ x
            slack = np.minimum(ax - d.lo, d.hi - ax)
            new = ~act & (slack < (0.05 if not act.any() else 1e-7))
            if not new.any():
                break
            act |= new
            rows = np.flatnonzero(act)
            solver = osqp.OSQP()
            solver.setup(sparse.triu(sparse.csc_matrix(d.P), format="csc"), d.q, sparse.csc_matrix(d.A[rows]),
                         d.lo[rows], d.hi[rows], eps_abs=1e-5, eps_rel=1e-5, max_iter=10000, polishing=True,
                         rho=1.0, adaptive_rho_interval=25, verbose=False)
            res = solver.solve(raise_error=False)
            status = str(res.info.status)
            if status != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
                fail.status = f"qp_{status.replace(' ', '_')}"
                return fail
            x = np.asarray(res.x)
        else:
            fail.status = "qp_max_rounds"
            return fail
        y = np.zeros(len(d.lo))
        if len(rows):
            y[rows] = res.y
    else:
        x, y = np.zeros(0), np.zeros(len(d.lo))
    status = "solved"
    rec = recover(fm, Solution(d.joint_states(x), "solved", 0, len(d.lo)))
    if not rec.feasible:
        fail.status = "qp_check_failed"
        return fail
    objective = rec.effort + s.w_t * float(dt.sum())
    if not grad:
        return QPValue(True, objective, rec.effort, np.zeros(len(dt)), status)
    use_osqp = bool(nv and len(rows) and method == "osqp")
    if use_osqp:
        solver.adjoint_derivative_compute(dx=d.P @ x + d.q)
        dPc, dAc = solver.adjoint_derivative_get_mat(as_dense=False, dP_as_triu=True)
        # densified with their shapes: osqp 1.1.3's as_dense infers the shape from the entries and drops empty
        # trailing rows and columns
        dA = sparse.csc_matrix((dAc.x, dAc.i, dAc.p), shape=(len(rows), nv)).toarray()
        dP = sparse.csc_matrix((dPc.x, dPc.i, dPc.p), shape=(nv, nv)).toarray()  # w.r.t. P's upper triangle
        dq, dl, du = solver.adjoint_derivative_get_vec()
    dV = np.empty(len(dt))
    for i in range(len(dt)):
        h = FD_REL * dt[i]
        plus, minus = dt.copy(), dt.copy()
        plus[i] += h
        minus[i] -= h
        gp, gm = dense_qp(c, plus, s), dense_qp(c, minus, s)
        if gp is None or gm is None:
            return QPValue(False, objective, rec.effort, np.zeros(len(dt)), "not_formed_near")
        a, b = gp[1], gm[1]
        dPi, dqi, dc0 = (a.P - b.P) / (2 * h), (a.q - b.q) / (2 * h), (a.c0 - b.c0) / (2 * h)
        dAi = (a.A[rows] - b.A[rows]) / (2 * h)
        with np.errstate(invalid="ignore"):  # infinite bounds (corridor rows have no lower one) do not move
            dli = np.where(np.isfinite(a.lo[rows]), (a.lo[rows] - b.lo[rows]) / (2 * h), 0.0)
            dui = np.where(np.isfinite(a.hi[rows]), (a.hi[rows] - b.hi[rows]) / (2 * h), 0.0)
        g = 0.5 * x @ dPi @ x + dqi @ x + dc0 + s.w_t  # the objective's own dependence on dt at fixed x
        if use_osqp:
            g += float(np.sum(dP * np.triu(dPi)) + dq @ dqi + np.sum(dA * dAi) + dl @ dli + du @ dui)
        elif len(rows):  # envelope: the Lagrangian's partial derivative at the primal-dual solution
            yr = y[rows]
            g += float(yr @ (dAi @ x - np.where(yr > 0, dui, dli)))
        dV[i] = g
    return QPValue(True, objective, rec.effort, dV, status)


class QPEffort(torch.autograd.Function):
    """The implicit layer: times (B,M_max) -> control effort of each sample's fixed-time QP at its first M times
    (B,), and whether that QP was solvable (B,) bool; backward: d effort / d times (`qp_value_and_grad`)."""

    @staticmethod
    def forward(ctx: Any, times: torch.Tensor, corridors: list[Corridor], qs: QPSettings,  # type: ignore[override]
                with_grad: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        t = times.detach().cpu().double().numpy()
        effort, ok, g = np.zeros(len(t)), np.zeros(len(t), bool), np.zeros(t.shape)
        for b, c in enumerate(corridors):
            M = len(c.hpolys)
            r = qp_value_and_grad(c, t[b, :M], qs, grad=with_grad)
            if r.ok:
                effort[b], ok[b] = r.effort, True
                g[b, :M] = r.grad - qs.w_t  # the effort's part of the objective's gradient
        ctx.save_for_backward(torch.from_numpy(g).to(times))
        ok_t = torch.from_numpy(ok).to(times.device)
        ctx.mark_non_differentiable(ok_t)
        return torch.from_numpy(effort).to(times), ok_t

    @staticmethod
    def backward(ctx: Any, g_effort: torch.Tensor, _g_ok: torch.Tensor):  # type: ignore[override]
        (g,) = ctx.saved_tensors
        return g * g_effort[:, None], None, None, None


def qp_losses(times: torch.Tensor, logits: torch.Tensor, batch: dict[str, torch.Tensor], w: LossWeights,
              qs: QPSettings, kappa: int, w_c: float = 1.0, with_grad: bool = True) -> dict[str, torch.Tensor]:
    """The paper's loss: where the fixed-time QP with the predicted times is solvable, l_F = w_c * (its control
    effort) + w_t * sum(t) (its objective for w_c = 1), back-propagated through the QP; elsewhere the reference-time
    form w_F ||t_ref - t||^2 + w_t sum(t). Token terms as in `losses`; "qp_ok" is the solvable share."""
    terms = losses(times, logits, batch, w)
    effort, ok = QPEffort.apply(times, batch_corridors(batch, kappa), qs, with_grad)
    mask = batch["segment_mask"].to(times.dtype)
    l_qp = w_c * effort + w.w_t * (times * mask).sum(1)
    l_F = torch.where(ok, l_qp, terms["l_F"])
    return {**terms, "l_F": l_F, "loss": l_F + w.w_S * terms["l_T"], "qp_ok": ok.to(times.dtype)}


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[AllocNet, dict[str, Any]]:
    """The trained model (eval mode) and the checkpoint's record (plain tensors, dicts, lists, numbers and strings:
    read with weights_only=True, so a checkpoint file cannot run code)."""
    ckpt = torch.load(path, map_location=device, weights_only=True)
    model = AllocNet(ModelConfig(**ckpt["model_config"])).to(device)
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def _loader(ds: ShardDataset, batch_size: int, workers: int, shuffle: bool, seed: int) -> DataLoader:
    g = torch.Generator().manual_seed(seed)
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=workers, collate_fn=collate_batch,
                      generator=g, persistent_workers=workers > 0)


def sample_keys(ds: ShardDataset, index: np.ndarray) -> list[str]:
    """`SHARD_ID:ROW` names (as `allocgen show` and the scorer name samples) of global sample indices."""
    from allocgen.storage.manifest import Manifest

    shards = Manifest.load(Path(ds.root)).shards
    starts = np.concatenate([[0], np.cumsum([int(e.get("n_samples", 0)) for e in shards])])
    s = np.searchsorted(starts, index, side="right") - 1
    return [f"{shards[k]['id']}:{int(g - starts[k])}" for k, g in zip(s.tolist(), np.asarray(index).tolist())]


def write_model_predictions(ckpt_path: str | Path, dataset: str | Path, out: str | Path, split: str = "all",
                            batch_size: int = 256, device: str = "cpu", allow_empty: bool = False) -> dict[str, Any]:
    """Predict every sample of `split` ("all" or a split of the checkpoint's protocol and seed) with a checkpoint
    and write the predictions file the scorer reads (`allocgen evaluate DIR --predictions OUT`): keys, times zero
    after the predicted segment count, n_segments, the dataset's fingerprint, and inference_ms: the model's CPU
    ms per problem (its batch's forward pass over the batch size), which the scorer adds to Comp. Time. The totals
    (CPU and wall ms per problem) also go to OUT + ".json" and are returned."""
    from allocgen.storage.predictions import dataset_fingerprint, write_predictions

    model, rec = load_checkpoint(ckpt_path, device)
    ds = ShardDataset(dataset, layout="allocnet")
    if split != "all":
        names = ("train", "val", "test")
        part = split_by_tile(ds, seed=int(rec["seed"]), protocol=str(rec["protocol"]), allow_empty=allow_empty)
        ds = part[names.index(split)]
    w = LossWeights(**rec["loss_weights"])
    keys: list[str] = []
    rows, counts, per = [], [], []
    cpu = wall = 0.0
    with torch.no_grad():
        for batch in _loader(ds, batch_size, 0, False, 0):
            batch = {k: v.to(device) for k, v in batch.items()}
            c0, w0 = time.process_time(), time.perf_counter()
            times, logits = model(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])
            M_hat = predicted_segments(logits, w.alpha)
            if device != "cpu":
                torch.cuda.synchronize()
            c1 = time.process_time() - c0
            cpu += c1
            wall += time.perf_counter() - w0
            per.append(np.full(len(times), 1e3 * c1 / len(times)))  # a batch's CPU time, shared by its problems
            keep = torch.arange(times.shape[1], device=times.device)[None] < M_hat[:, None]
            rows.append((times.double() * keep).cpu().numpy())
            counts.append(M_hat.cpu().numpy())
            keys += sample_keys(ds, batch["index"].cpu().numpy())
    n = len(keys)
    if n == 0:
        raise ValueError(f"{dataset}: split {split!r} has no samples")
    times_all = np.concatenate(rows)
    write_predictions(out, keys, times_all, np.concatenate(counts), dataset=dataset_fingerprint(dataset),
                      inference_ms=np.concatenate(per))
    info = {"predictions": str(out), "checkpoint": str(ckpt_path), "split": split, "n": n, "batch_size": batch_size,
            "device": device, "threads": torch.get_num_threads(),
            "inference_cpu_ms_per_problem": 1e3 * cpu / n, "inference_wall_ms_per_problem": 1e3 * wall / n}
    Path(str(out) + ".json").write_text(json.dumps(info, indent=1) + "\n")
    return info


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
    p.add_argument("--allow-empty", action="store_true",
                   help="accept a split that would be empty (split_by_tile's allow_empty: a warning instead of an error)")
    p.add_argument("--loss", choices=["qp", "supervised"], default="qp",
                   help="qp: the paper's loss (the fixed-time QP's objective where solvable, through the QP; else the "
                        "reference-time form); supervised: the reference-time form only (fast, no QP)")
    p.add_argument("--w-c", dest="w_c", type=float, default=1.0,
                   help="weight of the QP's control effort in l_F (1: the paper's equation; AllocNet's code uses 0.1)")
    p.add_argument("--out", help="checkpoint file (default: DATASET/allocnet.pt); holds the epoch of lowest val loss")
    p.add_argument("--evaluate", metavar="CKPT", help="write the predictions file of a checkpoint (no training)")
    p.add_argument("--predictions", metavar="FILE", help="with --evaluate: output (default: CKPT without .pt + "
                                                          ".predictions.npz; .h5 for HDF5)")
    p.add_argument("--split", choices=["all", "train", "val", "test"], default="all",
                   help="with --evaluate: samples to predict (all: every sample; the scorer picks its split)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; 1 on a busy machine)")
    for f, default in asdict(LossWeights()).items():
        p.add_argument(f"--{f.replace('_', '-')}", dest=f, type=float, default=default, help=f"loss weight (Table I: {default})")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.evaluate:
        out = args.predictions or str(Path(args.evaluate).with_suffix("")) + ".predictions.npz"
        try:
            info = write_model_predictions(args.evaluate, args.dataset, out, args.split, args.batch_size, args.device,
                                           args.allow_empty)
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            print(f"train_allocnet: {exc}", file=sys.stderr)
            return 2
        print(f"predictions: {info['predictions']} ({info['n']} samples; inference "
              f"{info['inference_cpu_ms_per_problem']:.3f} ms CPU / {info['inference_wall_ms_per_problem']:.3f} ms wall "
              f"per problem, batch {info['batch_size']}, {info['threads']} threads: {info['predictions']}.json)")
        print(f"score: allocgen evaluate {args.dataset} --predictions {info['predictions']}")
        return 0
    torch.manual_seed(args.seed)
    w = LossWeights(**{f: getattr(args, f) for f in asdict(LossWeights())})
    try:
        ds = ShardDataset(args.dataset, layout="allocnet")
        train, val, test = split_by_tile(ds, seed=args.seed, protocol=args.protocol, allow_empty=args.allow_empty)
    except (OSError, ValueError) as exc:
        print(f"train_allocnet: {args.dataset}: {str(exc).replace('allow_empty=True', '--allow-empty')}", file=sys.stderr)
        return 2
    envs = ds.tile_environments
    print(f"{args.dataset}: {len(ds)} samples, M_max {ds.M_max}, F_max {ds.F_max}; split ({args.protocol}) "
          f"train {len(train)} / val {len(val)} / test {len(test)} samples; loss {args.loss}", flush=True)
    if args.loss == "qp":
        qs = QPSettings.of_dataset(ds)
        kappa = ds.kappa

        def loss_fn(times: torch.Tensor, logits: torch.Tensor, batch: dict[str, torch.Tensor], w: LossWeights,
                    with_grad: bool = False) -> dict[str, torch.Tensor]:
            return qp_losses(times, logits, batch, w, qs, kappa, args.w_c, with_grad)
    else:
        loss_fn = losses  # type: ignore[assignment]
    cfg = ModelConfig(M_max=ds.M_max, F_max=ds.F_max)
    model = AllocNet(cfg).to(args.device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    train_dl = _loader(train, args.batch_size, args.workers, True, args.seed)
    val_dl = _loader(val, args.batch_size, args.workers, False, args.seed)
    test_dl = _loader(test, args.batch_size, args.workers, False, args.seed)
    history: list[dict[str, Any]] = []
    out = Path(args.out) if args.out else Path(args.dataset) / "allocnet.pt"
    best = float("inf")
    state: dict[str, torch.Tensor] | None = None
    run_cpu, run_wall = time.process_time(), time.perf_counter()
    for epoch in range(1, args.epochs + 1):
        t0 = time.perf_counter()
        model.train()
        total, n, solvable = 0.0, 0, 0.0
        for batch in train_dl:
            batch = {k: v.to(args.device) for k, v in batch.items()}
            times, logits = model(batch["stacked_hpolys"], batch["stacked_state"], batch["face_mask"])
            terms = qp_losses(times, logits, batch, w, qs, kappa, args.w_c) if args.loss == "qp" else losses(times, logits, batch, w)
            loss = terms["loss"].mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(times)
            n += len(times)
            solvable += float(terms["qp_ok"].sum()) if "qp_ok" in terms else 0.0
        v = evaluate(model, val_dl, w, envs, args.device, loss_fn).get("all", {})
        te = evaluate(model, test_dl, w, envs, args.device, loss_fn)
        rec = {"epoch": epoch, "train_loss": total / max(n, 1), "val_loss": float(v.get("loss", float("nan"))),
               "val_seg_acc": float(v.get("seg_acc", float("nan"))), "train_qp_solvable": solvable / max(n, 1),
               "test": {e: {k: float(x) for k, x in m.items()} for e, m in te.items()},
               "wall_s": time.perf_counter() - t0}
        history.append(rec)
        improved = rec["val_loss"] < best or state is None  # (an empty val split: the first epoch is kept)
        per_env = " ".join(f"{e}: loss {m['loss']:.2f} seg_acc {m['seg_acc']:.2f} time_err {m['time_err']:.3f} (n={m['n']:.0f})"
                           for e, m in te.items() if e != "all")
        qp_part = f" qp_solvable {rec['train_qp_solvable']:.2f}" if args.loss == "qp" else ""
        print(f"epoch {epoch}/{args.epochs} train_loss {rec['train_loss']:.3f} val_loss {rec['val_loss']:.3f} "
              f"val_seg_acc {rec['val_seg_acc']:.3f}{qp_part} | test {per_env} [{rec['wall_s']:.1f}s]"
              f"{' best' if improved else ''}", flush=True)
        if improved:
            best_epoch = epoch
            best = rec["val_loss"] if rec["val_loss"] < best else best
            state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        record = {"model_config": asdict(cfg), "loss_weights": asdict(w), "loss": args.loss, "w_c": args.w_c,
                  "best_epoch": best_epoch, "epochs": epoch,
                  "history": history, "dataset": str(args.dataset), "protocol": args.protocol, "seed": args.seed,
                  "cpu_s": time.process_time() - run_cpu, "wall_s": time.perf_counter() - run_wall,
                  "splits": {name: sorted({ds.tile_ids[t] for t in part.sample_tiles().tolist()})
                             for name, part in zip(("train", "val", "test"), (train, val, test))}}
        if improved or epoch == args.epochs:  # the weights of the best epoch; the record of every epoch so far
            torch.save({"state_dict": state, "epoch": record["best_epoch"], **record}, out)
    print(f"checkpoint: {out} (epoch {record['best_epoch']} of {args.epochs}, lowest val loss {best:.3f}; "
          f"{record['wall_s']:.0f} s wall, {record['cpu_s']:.0f} s CPU)")
    return 0

if __name__ == "__main__":
    sys.exit(main())
