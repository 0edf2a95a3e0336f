#!/usr/bin/env python3
"""Trains the learned hop-progress model of the fare-sim bench (`fare-grm`'s `fare-grm-sim`).

The model reads what fare-progress sends a GRM endpoint: the reference start (front view of
the episode's first observation) and one observation's three views (front, left wrist, right
wrist). It predicts that observation's progress potential Phi in [0, 1]; a hop's progress is
fare-sim's relative hop between the Phi of BEFORE and AFTER (positive: a share of what was
left; negative: a share of what had been achieved), the convention of the `client` backend.

Data: folders written by `fare-lab progress-data` (frames.bin, frames.jsonl, hops.jsonl,
meta.json): expert and bench-model episodes, real and imagined (decoded) frames, each with the
true Phi of the state it shows (for an imagined frame, the state the robot reached at that
step by executing that chunk).

Loss: mean squared error of Phi over random frames, plus the squared error of the predicted
hop over random hops (real and imagined), equally weighted.

    python training/train_grm.py --data /work/data/grm-train --out models/grm-sim --seed 0

Writes config.json and model.safetensors (the layout fare-grm loads), train_log.txt,
loss_curves.png, stats.json and reference_outputs.safetensors (a few inputs and this
PyTorch model's Phi for them, which fare-grm's forward pass is tested against).
"""

import argparse
import json
import math
import os
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

FORMAT = "fare-grm-sim"


def load_dataset(folder):
    meta = json.load(open(os.path.join(folder, "meta.json")))
    views = [tuple(v) for v in meta["views"]]
    fb = meta["frame_bytes"]
    raw = np.fromfile(os.path.join(folder, "frames.bin"), dtype=np.uint8)
    n = raw.size // fb
    raw = raw[: n * fb].reshape(n, fb)
    frames = [json.loads(l) for l in open(os.path.join(folder, "frames.jsonl"))]
    hops = [json.loads(l) for l in open(os.path.join(folder, "hops.jsonl"))]
    assert len(frames) == n, (len(frames), n)
    out = []
    off = 0
    for h, w in views:
        size = h * w * 3
        out.append(raw[:, off : off + size].reshape(n, h, w, 3))
        off += size
    return dict(meta=meta, views=views, top=out[0], left=out[1], right=out[2], frames=frames, hops=hops)


class GrmSim(nn.Module):
    def __init__(self, widths_top, widths_wrist, hidden, top, wrist):
        super().__init__()
        self.top = nn.Module()
        c = 6
        for i, w in enumerate(widths_top):
            setattr(self.top, f"conv{i}", nn.Conv2d(c, w, 3, stride=2, padding=1))
            c = w
        top_feat = c * (top[0] >> len(widths_top)) * (top[1] >> len(widths_top))
        self.wrist = nn.Module()
        c = 3
        for i, w in enumerate(widths_wrist):
            setattr(self.wrist, f"conv{i}", nn.Conv2d(c, w, 3, stride=2, padding=1))
            c = w
        wrist_feat = c * (wrist[0] >> len(widths_wrist)) * (wrist[1] >> len(widths_wrist))
        self.head = nn.Module()
        self.head.fc1 = nn.Linear(top_feat + 2 * wrist_feat, hidden)
        self.head.fc2 = nn.Linear(hidden, 1)
        self.nt, self.nw = len(widths_top), len(widths_wrist)

    def branch(self, mod, n, x):
        for i in range(n):
            x = F.relu(getattr(mod, f"conv{i}")(x))
        return x.flatten(1)

    def forward(self, ref_top, top, left, right):
        """uint8 NHWC images -> Phi in (0, 1)."""

        def f(x):
            return x.permute(0, 3, 1, 2).float() / 255.0

        t = self.branch(self.top, self.nt, torch.cat([f(ref_top), f(top)], 1))
        l = self.branch(self.wrist, self.nw, f(left))
        r = self.branch(self.wrist, self.nw, f(right))
        h = F.relu(self.head.fc1(torch.cat([t, l, r], 1)))
        return torch.sigmoid(self.head.fc2(h)).squeeze(1)


def rel_hop(before, after):
    """fare-sim's relative hop (0 where its denominator is 0), differentiable."""
    d = after - before
    denom = torch.where(d >= 0, 1.0 - before, before)
    return torch.where(denom > 1e-6, (d / denom.clamp_min(1e-6)).clamp(-1, 1), torch.zeros_like(d))


@torch.no_grad()
def add_reconstructions(args, rng, top, left, right, phi, ref, ep, kind, val_frame, hb, ha, ht, hval):
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from diffusers import AutoencoderKLWan
    from train import vae_decode, vae_encode

    vae = AutoencoderKLWan.from_pretrained(args.vae).eval()
    real_train = np.nonzero((kind == "real") & ~val_frame)[0]
    pick = np.sort(rng.choice(real_train, size=min(args.recon_frames, len(real_train)), replace=False))

    def recon(x):
        px = x.permute(0, 3, 1, 2).float().div(255.0).mul(2).sub(1).unsqueeze(2)
        mu, _ = vae_encode(vae, px)
        y = vae_decode(vae, mu)[:, :, 0].clamp(-1, 1)
        return ((y + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()

    t0 = time.time()
    rt, rl, rr = [], [], []
    for i in range(0, len(pick), 256):
        j = torch.as_tensor(pick[i : i + 256])
        rt.append(recon(top[j]))
        rl.append(recon(left[j]))
        rr.append(recon(right[j]))
    n = len(phi)
    new_idx = np.arange(n, n + len(pick))
    where = dict(zip(pick.tolist(), new_idx.tolist()))
    # hops whose AFTER was reconstructed: the same BEFORE, the reconstruction as AFTER
    sel = [i for i in range(len(hb)) if not hval[i] and int(ha[i]) in where and kind[ha[i]] == "real"]
    print(f"reconstructed {len(pick)} real frames through {args.vae} in {time.time() - t0:.0f} s; "
          f"{len(sel)} hops with a reconstructed AFTER", flush=True)
    return (
        torch.cat([top, torch.cat(rt)]),
        torch.cat([left, torch.cat(rl)]),
        torch.cat([right, torch.cat(rr)]),
        torch.cat([phi, phi[torch.as_tensor(pick)]]),
        np.concatenate([ref, ref[pick]]),
        np.concatenate([ep, ep[pick]]),
        np.concatenate([kind, np.array(["recon"] * len(pick), dtype=object)]),
        (new_idx, hb[sel], np.array([where[int(ha[i])] for i in sel]), ht[torch.as_tensor(sel, dtype=torch.long)]),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a `fare-lab progress-data` folder (training seeds)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=128, help="frames and hops per step (each)")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--val-share", type=float, default=0.1, help="episodes held out for validation")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vae", default="models/bench-v3/vae",
                    help="the bench model's VAE: real frames reconstructed through it are trained on too ('' for none)")
    ap.add_argument("--recon-frames", type=int, default=20000, help="real training frames reconstructed through --vae")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    d = load_dataset(args.data)
    seeds = d["meta"]["seeds"]
    if seeds[1] > 1000:
        raise SystemExit(f"--data: seeds {seeds} reach the evaluation seeds (>= 1000)")
    n = len(d["frames"])
    ep = np.array([f["episode"] for f in d["frames"]])
    phi = torch.tensor([f["phi"] for f in d["frames"]], dtype=torch.float32)
    ref = np.array([f["reference"] for f in d["frames"]])
    imagined = np.array([f["kind"] == "imagined" for f in d["frames"]])
    episodes = np.unique(ep)
    val_eps = set(rng.choice(episodes, size=max(1, int(len(episodes) * args.val_share)), replace=False).tolist())
    val_frame = np.array([e in val_eps for e in ep])
    train_frames = np.nonzero(~val_frame)[0]
    hops = d["hops"]
    hb = np.array([h["before"] for h in hops])
    ha = np.array([h["after"] for h in hops])
    ht = torch.tensor([h["true_hop"] for h in hops], dtype=torch.float32)
    hkind = np.array([h["kind"] for h in hops])
    hval = val_frame[hb]
    train_hops = np.nonzero(~hval)[0]
    top = torch.from_numpy(d["top"])
    left = torch.from_numpy(d["left"])
    right = torch.from_numpy(d["right"])
    kind = np.array([f["kind"] for f in d["frames"]], dtype=object)
    n_recon = 0
    if args.vae and args.recon_frames > 0:
        # VAE reconstructions: what the world model's decoded frames look like, with the true
        # Phi of the real frame; and hops from a real BEFORE to a reconstructed AFTER, which
        # is how an imagined frame is judged (o_t real, the hypothesis' last frame decoded).
        top, left, right, phi, ref, ep, kind, extra = add_reconstructions(
            args, rng, top, left, right, phi, ref, ep, kind, val_frame, hb, ha, ht, hval)
        n_recon = len(extra[0])
        val_frame = np.concatenate([val_frame, np.zeros(n_recon, dtype=bool)])
        hb = np.concatenate([hb, extra[1]])
        ha = np.concatenate([ha, extra[2]])
        ht = torch.cat([ht, extra[3]])
        hkind = np.concatenate([hkind, np.array(["recon"] * len(extra[1]))])
        hval = np.concatenate([hval, np.zeros(len(extra[1]), dtype=bool)])
        train_frames = np.nonzero(~val_frame)[0]
        train_hops = np.nonzero(~hval)[0]
        imagined = np.concatenate([imagined, np.zeros(n_recon, dtype=bool)])
    cfg = {
        "format": FORMAT,
        "version": 1,
        "top": list(d["views"][0]),
        "wrist": list(d["views"][1]),
        "widths_top": [16, 32, 64, 64],
        "widths_wrist": [16, 32, 32],
        "hidden": 128,
    }
    model = GrmSim(cfg["widths_top"], cfg["widths_wrist"], cfg["hidden"], cfg["top"], cfg["wrist"])
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    warm = 100

    def lr_at(s):
        if s < warm:
            return args.lr * (s + 1) / warm
        return args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (s - warm) / max(1, args.steps - warm))))

    def predict(idx):
        idx = torch.as_tensor(idx)
        return model(top[torch.as_tensor(ref[idx.numpy()])], top[idx], left[idx], right[idx])

    os.makedirs(args.out, exist_ok=True)
    log = open(os.path.join(args.out, "train_log.txt"), "w")

    def say(s):
        print(s, flush=True)
        log.write(s + "\n")
        log.flush()

    say(f"data {args.data}: {n} frames ({imagined.sum()} imagined), {len(hops)} hops, "
        f"{len(episodes)} episodes ({len(val_eps)} held out), seeds {seeds}; model {params} parameters")
    history = []

    def evaluate():
        model.eval()
        with torch.no_grad():
            vi = np.nonzero(hval)[0]
            pb = torch.cat([predict(hb[vi[i : i + 512]]) for i in range(0, len(vi), 512)])
            pa = torch.cat([predict(ha[vi[i : i + 512]]) for i in range(0, len(vi), 512)])
            ph = rel_hop(pb, pa).numpy()
            tv = ht[vi].numpy()
            res = {}
            for kind in ["real", "imagined"]:
                m = hkind[vi] == kind
                if m.sum() > 2:
                    r = float(np.corrcoef(ph[m], tv[m])[0, 1])
                    big = m & (np.abs(tv) > 0.05)
                    sign = float((np.sign(ph[big]) == np.sign(tv[big])).mean()) if big.sum() else float("nan")
                    res[kind] = {"hops": int(m.sum()), "pearson_r": r, "sign_right": sign}
            vf = np.nonzero(val_frame)[0]
            pf = torch.cat([predict(vf[i : i + 512]) for i in range(0, len(vf), 512)])
            res["phi_mae"] = float((pf - phi[vf]).abs().mean())
        model.train()
        return res

    for step in range(args.steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        fi = rng.choice(train_frames, size=args.batch)
        hi = rng.choice(train_hops, size=args.batch)
        pf = predict(fi)
        loss_phi = F.mse_loss(pf, phi[fi])
        both = predict(np.concatenate([hb[hi], ha[hi]]))
        pb, pa = both[: args.batch], both[args.batch :]
        loss_hop = F.mse_loss(rel_hop(pb, pa), ht[hi])
        loss_phi_h = F.mse_loss(both, torch.cat([phi[hb[hi]], phi[ha[hi]]]))
        loss = loss_phi + loss_phi_h + loss_hop
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == args.steps - 1:
            history.append({"step": step, "phi": loss_phi.item(), "hop": loss_hop.item(), "t": time.time() - t0})
        if (step + 1) % 500 == 0 or step == args.steps - 1:
            res = evaluate()
            history[-1]["val"] = res
            say(f"step {step + 1}: loss phi {loss_phi.item():.4f} hop {loss_hop.item():.4f}; val {json.dumps(res)} ({time.time() - t0:.0f} s)")

    # Checkpoint in fare-grm's layout.
    tensors = {k: v.detach().contiguous().float() for k, v in model.state_dict().items()}
    save_file(tensors, os.path.join(args.out, "model.safetensors"))
    json.dump(cfg, open(os.path.join(args.out, "config.json"), "w"), indent=2)
    # Reference outputs: eight held-out frames (imagined ones among them) through this model.
    model.eval()
    vf = np.nonzero(val_frame)[0]
    pick = np.concatenate([rng.choice(vf[~imagined[vf]], 5, replace=False), rng.choice(vf[imagined[vf]], 3, replace=False)]) if imagined[vf].sum() >= 3 else rng.choice(vf, 8, replace=False)
    with torch.no_grad():
        out = predict(pick)
    save_file(
        {
            "reference_top": top[torch.as_tensor(ref[pick])].contiguous(),
            "top": top[pick].contiguous(),
            "left": left[pick].contiguous(),
            "right": right[pick].contiguous(),
            "phi": out.contiguous(),
        },
        os.path.join(args.out, "reference_outputs.safetensors"),
    )
    final = evaluate()
    stats = {
        "format": FORMAT,
        "parameters": params,
        "vae_reconstructions": {"vae": args.vae, "frames": n_recon},
        "data": {"folder": args.data, "frames": n, "imagined_frames": int(imagined.sum()), "hops": len(hops), "seeds": seeds, "episodes": len(episodes), "held_out_episodes": len(val_eps)},
        "command": f"python training/train_grm.py --data {args.data} --out {args.out} --seed {args.seed} --steps {args.steps} --batch {args.batch} --lr {args.lr} --vae {args.vae} --recon-frames {args.recon_frames}",
        "seed": args.seed,
        "steps": args.steps,
        "wall_s": time.time() - t0,
        "validation": final,
        "torch": torch.__version__,
        "threads": args.threads,
    }
    json.dump(stats, open(os.path.join(args.out, "stats.json"), "w"), indent=2)
    json.dump(history, open(os.path.join(args.out, "loss_history.json"), "w"))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        s = [h["step"] for h in history]
        ax.semilogy(s, [h["phi"] for h in history], label="Phi MSE (frames)")
        ax.semilogy(s, [h["hop"] for h in history], label="hop MSE")
        ax.set_xlabel("step")
        ax.legend()
        ax.set_title("fare-grm-sim training")
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, "loss_curves.png"), dpi=80)
    except ImportError:
        pass
    say(f"done in {time.time() - t0:.0f} s: {json.dumps(final)}")


if __name__ == "__main__":
    main()
