"""The trainer's QP implicit layer (examples/train_allocnet.py, loss "qp"): time and accuracy of d objective / d times
on real corridors of a built dataset, three ways, against central finite differences of the project's own
fixed-time QP objective (pipeline.qp.fixed_time_qp at a tight tolerance):

- osqp:      OSQP's adjoint derivatives (osqp >= 1.0) w.r.t. the QP data, chained with the data's derivatives in t
             (what the trainer uses);
- envelope:  the Lagrangian's partial derivatives at OSQP's primal-dual solution (value-function sensitivity;
             no library derivative, a cross-check);
- proxsuite: proxsuite 0.8's PyTorch QP layer (proxsuite.torch.qplayer.QPFunction) on the full problem, chained the
             same way (skipped, saying so, when proxsuite is not installed: it is not a dependency).

    .venv/bin/python tests/bench/bench_qp_layer.py data/benchmark [--n 24] [--scale 1.1]

Times are CPU seconds (process_time) per batch of n corridors, forward + backward; agreement is the largest
relative error of the gradient over the batch (|g - fd| / max(|fd|, 1)).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def trainer():
    spec = importlib.util.spec_from_file_location("train_allocnet", REPO / "examples" / "train_allocnet.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["train_allocnet"] = mod
    spec.loader.exec_module(mod)
    return mod


def proxsuite_grad(mod, c, dt: np.ndarray, qs) -> np.ndarray | None:
    """d objective / d dt through proxsuite's torch QP layer on the full dense problem, data chained by differences."""
    import torch
    from proxsuite.torch.qplayer import QPFunction

    def data(t: np.ndarray):
        got = mod.dense_qp(c, t, qs)
        return None if got is None else got[1]

    d = data(dt)
    if d is None or d.P.shape[0] == 0:
        return None
    big = 1e20
    T = lambda a: torch.tensor(a, dtype=torch.float64, requires_grad=True)  # noqa: E731
    Q, p, G = T(d.P), T(d.q), T(d.A)
    lo, hi = T(np.maximum(d.lo, -big)), T(np.minimum(d.hi, big))
    n = d.P.shape[0]
    A, b = torch.empty(0, n, dtype=torch.float64), torch.empty(0, dtype=torch.float64)
    x = QPFunction(eps=1e-9, maxIter=2000)(Q, p, A, b, G, lo, hi)[0].reshape(-1)
    f = 0.5 * x @ Q @ x + p @ x
    f.backward()
    out = np.empty(len(dt))
    for i in range(len(dt)):
        h = mod.FD_REL * dt[i]
        up, down = dt.copy(), dt.copy()
        up[i] += h
        down[i] -= h
        a, bb = data(up), data(down)
        with np.errstate(invalid="ignore"):
            dl = np.where(np.isfinite(a.lo), (a.lo - bb.lo) / (2 * h), 0.0)
            du = np.where(np.isfinite(a.hi), (a.hi - bb.hi) / (2 * h), 0.0)
        out[i] = (float(np.sum(G.grad.numpy() * (a.A - bb.A) / (2 * h))) + float(lo.grad.numpy() @ dl)
                  + float(hi.grad.numpy() @ du) + (a.c0 - bb.c0) / (2 * h) + qs.w_t)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--n", type=int, default=24, help="corridors in the batch")
    ap.add_argument("--scale", type=float, default=1.1, help="times = scale x reference times")
    args = ap.parse_args()
    from allocgen.pipeline.qp import OSQPSettings, QPProblem, fixed_time_qp
    from allocgen.storage import ShardDataset, collate_batch

    mod = trainer()
    ds = ShardDataset(args.dataset, layout="allocnet")
    qs = mod.QPSettings.of_dataset(ds)
    idx = np.linspace(0, len(ds) - 1, args.n).astype(int).tolist()
    batch = collate_batch(ds.__getitems__(idx))
    cors = mod.batch_corridors(batch, ds.kappa)
    dts = [batch["traj_times"][b, : len(c.hpolys)].double().numpy() * args.scale for b, c in enumerate(cors)]
    tight = OSQPSettings(eps=1e-10, max_iter=40000)

    def objective(c, dt):
        r = fixed_time_qp(QPProblem.of(c.hpolys, c.start, c.goal, dt, qs.kappa, qs.v_max, qs.a_max, qs.j_max, qs.n_res),
                          settings=tight)
        return r.effort + qs.w_t * float(dt.sum()) if r.feasible else float("nan")

    fd = []
    for c, dt in zip(cors, dts):
        g = []
        for i in range(len(dt)):
            h = 1e-4 * dt[i]
            up, down = dt.copy(), dt.copy()
            up[i] += h
            down[i] -= h
            g.append((objective(c, up) - objective(c, down)) / (2 * h))
        fd.append(np.array(g))
    mod.qp_value_and_grad(cors[0], dts[0], qs)  # compile / warm up
    methods = ["osqp", "envelope"]
    try:
        import proxsuite.torch.qplayer  # noqa: F401
        methods.append("proxsuite")
    except ImportError:
        print("proxsuite: not installed (pip install proxsuite==0.8.0 to measure it)")
    print(f"{args.dataset}: {args.n} corridors (M {[len(c.hpolys) for c in cors]}), times = {args.scale} x reference")
    for m in methods:
        t0 = time.process_time()
        grads = []
        for c, dt in zip(cors, dts):
            if m == "proxsuite":
                grads.append(proxsuite_grad(mod, c, dt, qs))
            else:
                r = mod.qp_value_and_grad(c, dt, qs, method=m)
                grads.append(r.grad if r.ok else None)
        cpu = time.process_time() - t0
        errs = [float(np.max(np.abs(g - f) / np.maximum(np.abs(f), 1.0))) for g, f in zip(grads, fd)
                if g is not None and np.all(np.isfinite(f))]
        print(f"{m:10s} {cpu:7.2f} s CPU per batch ({1e3 * cpu / args.n:6.1f} ms per corridor), solvable "
              f"{sum(g is not None for g in grads)}/{args.n}, compared {len(errs)}: max rel. error "
              f"{max(errs) if errs else float('nan'):.2e}, median {np.median(errs) if errs else float('nan'):.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
