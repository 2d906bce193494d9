"""Offline: a deep ensemble of heads on the frozen fused features (issue 33, "a small deep ensemble
of heads"): K heads shaped like the DPM's (1552 -> 32 -> 1), each trained from its own seed on its
own bootstrap draw of the fit windows (factory seed 20), labels "a collision follows within 5 s"
(any contact, the shipped corpus' truth), the positives weighted to balance. The signal is the
standard deviation of the K heads' probabilities; scored like `risk-plugin uncertainty`'s detector.
Usage: head_ensemble.py FIT_EVAL FAMILIAR_EVAL KIND=EVAL ..."""
import glob
import sys
import time

import numpy as np
import pyarrow.compute as pc
import torch
from sklearn.metrics import roc_auc_score

from risk_plugin.plugin.risklog import read_log

K, EPOCHS, HORIZON = 5, 4, 5.0
MIX = ("bus", "coach", "truck", "trailer", "delivery", "taxi", "emergency", "motorcycle", "moped", "bicycle")


def rows(d, with_labels=False, mixed_only=False):
    xs, ys = [], []
    for f in sorted(glob.glob(f"{d}/runs/*.features.npz")):
        z = np.load(f)
        x = z["fused"].astype(np.float32)
        keep = np.ones(len(x), bool)
        if mixed_only:
            keep = np.array([v.split("_")[0] in MIX for v in z["vehicle_id"].astype(str)])
        xs.append(x[keep])
        if with_labels:
            log = read_log(f.replace(".features.npz", ".parquet"))
            dpm = log.filter(pc.equal(log.column("method"), "dpm"))
            ttc = dpm.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(float)
            ys.append((np.nan_to_num(ttc, nan=np.inf) <= HORIZON)[keep])
    return np.concatenate(xs), (np.concatenate(ys) if with_labels else None)


def train_heads(x, y):
    heads = []
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xt = torch.from_numpy((x - mu) / sd)
    yt = torch.from_numpy(y.astype(np.float32))
    for k in range(K):
        g = torch.Generator().manual_seed(k)
        idx = torch.randint(0, len(x), (len(x),), generator=g)  # bootstrap draw
        torch.manual_seed(k)
        head = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 32), torch.nn.ReLU(), torch.nn.Linear(32, 1))
        opt = torch.optim.Adam(head.parameters(), lr=1e-3, weight_decay=1e-4)
        pos = float(yt[idx].mean())
        lossf = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor((1 - pos) / max(pos, 1e-6)))
        for _ in range(EPOCHS):
            perm = idx[torch.randperm(len(idx), generator=g)]
            for i in range(0, len(perm), 512):
                b = perm[i:i + 512]
                opt.zero_grad()
                lossf(head(xt[b]).squeeze(1), yt[b]).backward()
                opt.step()
        heads.append(head.eval())
    return heads, mu, sd


def spread(heads, mu, sd, x):
    with torch.no_grad():
        xt = torch.from_numpy((x - mu) / sd)
        p = torch.stack([torch.sigmoid(h(xt).squeeze(1)) for h in heads])
    return p.std(0).numpy(), p.mean(0).numpy()


if __name__ == "__main__":
    torch.set_num_threads(1)
    t0 = time.time()
    x, y = rows(sys.argv[1], with_labels=True)
    heads, mu, sd = train_heads(x, y)
    print(f"trained {K} heads on {len(x)} windows ({int(y.sum())} positive) in {time.time() - t0:.0f} s")
    xf, yf = rows(sys.argv[2], with_labels=True)
    sf, pf = spread(heads, mu, sd, xf)
    print(f"familiar: ensemble-mean AUROC of the collision label {roc_auc_score(yf, pf):.3f}")
    cut = np.quantile(spread(heads, mu, sd, x)[0], 0.99)
    for item in sys.argv[3:]:
        kind, d = item.split("=")
        xu, _ = rows(d, mixed_only=kind.startswith("vehicle"))
        su, _ = spread(heads, mu, sd, xu)
        auc = roc_auc_score(np.r_[np.zeros(len(sf)), np.ones(len(su))], np.r_[sf, su])
        print(f"{kind}: AUROC {auc:.3f} ({np.mean(su >= cut):.0%} / {np.mean(sf >= cut):.0%} above the fit's 0.99 quantile)")
