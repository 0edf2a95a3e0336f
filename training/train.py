"""Trains the `bench` LingBot-VA (the real architecture at small sizes) on successful demos and
writes a checkpoint folder fare serves through the same loader as the released one:

    python training/train.py --data DATA... --out CKPT --resume STATE --seed 0   # training/bench-v3.sh
    fare serve --config CKPT/fare.toml

Stages (each logged, with a tqdm bar):
1. action statistics: per canonical channel q01/q99 of the executed actions (fare's quantile
   normalisation), written to fare.toml's [model.run];
2. the Wan2.2 VAE (diffusers AutoencoderKLWan, small widths) trained for reconstruction of the
   T-shape canvas exactly as fare composes it: cam_high encoded on its own stream, the two wrists
   together on theirs, latents placed wrists-above-top, the canvas decoded as one; then its
   latent statistics (latents_mean/std) are fitted and `vae/` is written with save_pretrained;
3. the transformer by flow matching on every history shape fare builds (README: "History
   forms"): whole demos (Continue), demo suffixes on a restarted VAE stream pinned at position
   0 (Reset), and kept demo prefixes followed by a later keyframe pinned right after them
   (Prefix), each one block-masked sequence of clean and noisy chunks
   (lingbot_torch.sequence_mask): what every noisy chunk sees is what fare's chunk procedure
   gives it (positions, pinned first frames, timestep schedule and shifts); resumable
   (--resume DIR);
4. evaluation on held-out episodes with the cached chunk procedure (the function fare runs);
5. the checkpoint: transformer/, vae/, text_embeddings.safetensors, fare.toml, stats.json,
   train_log.txt, loss_curves.png.

Text: one instruction, so its embedding is a fixed random tensor (seeded), precomputed in
text_embeddings.safetensors (fare's model.text_embeddings); no umT5 is trained or shipped."""
import argparse
import copy
import json
import math
import os
import random
import sys
import time

import numpy as np
import torch
import torch.nn.functional as Fn
from safetensors import safe_open
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import lingbot_torch as lb  # noqa: E402

# Names fare uses for the three cameras (RoboTwin order), and the data's tensor names.
FARE_CAMERAS = ['cam_high', 'cam_left_wrist', 'cam_right_wrist']
DATA_VIEWS = ['top', 'left', 'right']
WARM_UP_INSTRUCTION = 'warm up'  # fare-server's warm-up pass instruction
MIN_QUANTILE_RANGE = 1e-2  # a channel whose q99-q01 is narrower is widened to this (see README)


def log(msg, fh=None):
    print(msg, flush=True)
    if fh:
        fh.write(msg + '\n'); fh.flush()


# ----------------------------------------------------------------------------------------------
# data
def load_datasets(dirs, max_episodes=None):
    """Several recorded datasets as one: the first's meta (the others must have the same
    cameras and cadence) and every successful episode of each, in order."""
    meta, eps = None, []
    for d in dirs:
        m, e = load_dataset(d, max_episodes)
        if meta is None:
            meta = m
        else:
            for k in ('cameras', 'action_per_frame', 'keyframe_every', 'instruction'):
                if m.get(k) != meta.get(k):
                    raise ValueError(f'{d}/meta.json: {k} {m.get(k)!r} differs from {dirs[0]}: {meta.get(k)!r}')
        for x in e:
            x['dataset'] = d
        eps += e
    return meta, eps


def pushed_steps(info, steps):
    """[steps] bool: the steps a DART-style push moved (fare-sim's `pushes` metadata)."""
    m = torch.zeros(steps, dtype=torch.bool)
    for p in info.get('pushes', []):
        m[p['step']:p['step'] + p['steps']] = True
    return m


def load_dataset(d, max_episodes=None):
    meta = json.load(open(os.path.join(d, 'meta.json')))
    if meta.get('keyframe_every', 4) != 4:
        raise ValueError(f'{d}/meta.json: keyframe_every must be 4 (one VAE latent per 4 keyframes)')
    if meta.get('action_channels', 16) != 16:
        raise ValueError(f'{d}/meta.json: action_channels must be 16 (RoboTwin layout)')
    names = [c['name'] for c in meta['cameras']]
    eps = []
    for e in meta['episodes']:
        if not e.get('success', True):
            continue
        path = os.path.join(d, e['file'])
        t = load_file(path)
        with safe_open(path, 'pt') as f:
            info = json.loads((f.metadata() or {}).get('fare_sim', '{}'))
        views = []
        for i, n in enumerate(names):
            key = f'view_{n}' if f'view_{n}' in t else f'view_{DATA_VIEWS[i]}'
            views.append(t[key])
        acts = t['actions'].float()
        eps.append({'views': views, 'actions': acts, 'seed': e.get('seed'), 'file': e['file'],
                    'pushed': pushed_steps(info, acts.shape[0]), 'displaced': bool(info.get('displaced_start'))})
        if max_episodes and len(eps) >= max_episodes:
            break
    if not eps:
        raise ValueError(f'{d}: no successful episodes')
    return meta, eps


def suffix(ep, j):
    """The demo from keyframe 4j on (step 16j with 16 actions per latent frame): a successful
    demonstration from a mid-task state, the data of a Reset (and of a Prefix's pinned part)."""
    if j == 0:
        return ep
    k, per_kf = 4 * j, 4  # keyframe_every (load_dataset checks it)
    return dict(ep, views=[v[k:] for v in ep['views']], actions=ep['actions'][k * per_kf:],
                pushed=ep['pushed'][k * per_kf:])


def pad_episode(ep, A, F):
    """Truncates the actions to whole keyframe groups and pads (holding the last action and the
    last keyframe) to whole chunks: chunk 0 = 1 observed latent frame (A actions, 4 keyframes) after
    the pinned first frame, every later chunk F latent frames. `frame_pushed` [n_chunks*F] bool:
    latent frames whose actions include a pushed step (frame 0, the pinned one, never)."""
    K = ep['views'][0].shape[0]
    steps = min(ep['actions'].shape[0], 4 * (K - 1))
    per_lat = A
    lat_obs = math.ceil(steps / per_lat)            # observed latent frames after frame 0
    n_chunks = 1 + math.ceil(max(lat_obs - (F - 1), 0) / F)
    lat_total = F * n_chunks                         # including the pinned frame 0
    T = (lat_total - 1) * per_lat
    acts = ep['actions'][:steps]
    acts = torch.cat([acts, acts[-1:].expand(T - steps, -1)], 0) if T > steps else acts[:T]
    Kp = 1 + T // 4
    views = [torch.cat([v[:1 + steps // 4], v[steps // 4:steps // 4 + 1].expand(Kp - 1 - steps // 4, -1, -1, -1)], 0)
             if Kp > 1 + steps // 4 else v[:Kp] for v in ep['views']]
    pushed = ep.get('pushed', torch.zeros(steps, dtype=torch.bool))[:steps]
    pushed = torch.cat([pushed, torch.zeros(T - steps, dtype=torch.bool)]) if T > steps else pushed[:T]
    frame_pushed = torch.cat([torch.zeros(1, dtype=torch.bool), pushed.view(-1, per_lat).any(1)])
    return {'views': views, 'actions': acts, 'n_chunks': n_chunks, 'steps': steps, 'frame_pushed': frame_pushed}


def restart_points(ep, A, F):
    """The keyframe groups j >= 1 at which a Reset/Prefix may restart a demo: o_t = keyframe 4j
    (a latent-frame boundary, where every executed chunk ends), with at least one more latent
    frame of demo after it."""
    K = ep['views'][0].shape[0]
    steps = min(ep['actions'].shape[0], 4 * (K - 1))
    return list(range(1, (steps - A) // A + 1))


def fit_quantiles(eps, used, action_dim=30):
    allx = torch.cat([e['actions'] for e in eps], 0).double()
    q01 = [0.0] * action_dim; q99 = [0.0] * action_dim
    widened = []
    for i, j in enumerate(used):
        lo, hi = torch.quantile(allx[:, i], 0.01).item(), torch.quantile(allx[:, i], 0.99).item()
        if hi - lo < MIN_QUANTILE_RANGE:
            mid = (hi + lo) / 2
            lo, hi = mid - MIN_QUANTILE_RANGE / 2, mid + MIN_QUANTILE_RANGE / 2
            widened.append(j)
        q01[j], q99[j] = lo, hi
    return q01, q99, widened


# ----------------------------------------------------------------------------------------------
# VAE
def make_vae(base_dim, dec_dim, res_blocks):
    from diffusers import AutoencoderKLWan
    return AutoencoderKLWan(base_dim=base_dim, decoder_base_dim=dec_dim, z_dim=48, dim_mult=[1, 2, 4, 4],
                            num_res_blocks=res_blocks, attn_scales=[], temperal_downsample=[False, True, True],
                            latents_mean=[0.0] * 48, latents_std=[1.0] * 48, is_residual=True,
                            in_channels=12, out_channels=12, patch_size=2, scale_factor_temporal=4,
                            scale_factor_spatial=16)


def vae_encode(vae, x):
    """[B,3,T,H,W] in [-1,1] -> (mu, logvar) [B,48,1+(T-1)/4,h,w]: diffusers' _encode (first frame
    alone, then groups of 4 on the causal feature cache = fare's streaming encoder)."""
    from diffusers.models.autoencoders.autoencoder_kl_wan import patchify
    vae.clear_cache()
    x = patchify(x, patch_size=2)
    outs = []
    for i in range(1 + (x.shape[2] - 1) // 4):
        vae._enc_conv_idx = [0]
        sl = x[:, :, :1] if i == 0 else x[:, :, 1 + 4 * (i - 1):1 + 4 * i]
        outs.append(vae.encoder(sl, feat_cache=vae._enc_feat_map, feat_idx=vae._enc_conv_idx))
    enc = vae.quant_conv(torch.cat(outs, 2))
    vae.clear_cache()
    return enc[:, :48], enc[:, 48:]


def vae_decode(vae, z):
    """diffusers' _decode without the final clamp (so the loss has gradients everywhere)."""
    from diffusers.models.autoencoders.autoencoder_kl_wan import unpatchify
    vae.clear_cache()
    x = vae.post_quant_conv(z)
    outs = []
    for i in range(z.shape[2]):
        vae._conv_idx = [0]
        outs.append(vae.decoder(x[:, :, i:i + 1], feat_cache=vae._feat_map, feat_idx=vae._conv_idx,
                                first_chunk=(i == 0)))
    vae.clear_cache()
    return unpatchify(torch.cat(outs, 2), patch_size=2)


def to_pixels(v):
    """uint8 [..., T, H, W, 3] -> float [..., 3, T, H, W] in [-1, 1] (fare: p/255*2-1)."""
    x = v.float() / 255.0 * 2 - 1
    return x.movedim(-1, -4)


def canvas_latents(vae, high, wrists):
    """fare's T-shape: cam_high on its own stream, the wrists as one batch of 2 on theirs; the
    canvas = [left | right] stacked above high. high [B,3,T,H,W], wrists [B,2,3,T,h,w]."""
    B = high.shape[0]
    mh, lvh = vae_encode(vae, high)
    mw, lvw = vae_encode(vae, wrists.flatten(0, 1))
    mw, lvw = mw.unflatten(0, (B, 2)), lvw.unflatten(0, (B, 2))
    top = torch.cat([mw[:, 0], mw[:, 1]], 4); topl = torch.cat([lvw[:, 0], lvw[:, 1]], 4)
    return torch.cat([top, mh], 3), torch.cat([topl, lvh], 3)


def canvas_pixels(high, wrists):
    top = torch.cat([wrists[:, 0], wrists[:, 1]], 4)
    return torch.cat([top, high], 3)


def episode_pixels(ep):
    high = to_pixels(ep['views'][0])[None]
    wr = torch.stack([to_pixels(ep['views'][1]), to_pixels(ep['views'][2])], 0)[None]
    return high, wr


def sample_clip(eps, latent_frames, rng):
    """A random clip of 1 + 4*latent_frames keyframes from a random episode (any start: fare
    restarts the stream on arbitrary frames after a Prefix/Reset)."""
    ep = eps[rng.randrange(len(eps))]
    K = ep['views'][0].shape[0]
    T = 1 + 4 * latent_frames
    s = rng.randrange(max(K - T + 1, 1))
    sl = lambda v: v[s:s + T] if v.shape[0] >= s + T else torch.cat([v[s:], v[-1:].expand(s + T - v.shape[0], -1, -1, -1)])
    high = to_pixels(sl(ep['views'][0]))
    wr = torch.stack([to_pixels(sl(ep['views'][1])), to_pixels(sl(ep['views'][2]))], 0)
    return high, wr


def budget_used(step, steps, t0, minutes):
    """How much of a training loop's budget is used: of its steps or of its wall-clock
    minutes since `t0`, whichever is more."""
    return max(step / steps, (time.time() - t0) / (60 * minutes))


def clipped_step(opt, params, loss):
    """One optimiser step on `loss`, with the gradient of `params` clipped to norm 1."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()


def train_vae(a, eps, fh, tqdm):
    vae = make_vae(a.vae_base, a.vae_dec_base, a.vae_res_blocks)
    n = sum(p.numel() for p in vae.parameters())
    log(f'[vae] AutoencoderKLWan base {a.vae_base}/{a.vae_dec_base}, res blocks {a.vae_res_blocks}: {n/1e6:.2f}M params', fh)
    opt = torch.optim.AdamW(vae.parameters(), lr=a.vae_lr, weight_decay=0.0)
    rng = random.Random(a.seed + 1)
    t0 = time.time(); hist = []
    bar = tqdm(total=a.vae_steps, desc='vae', dynamic_ncols=True)
    for step in range(a.vae_steps):
        frac = budget_used(step, a.vae_steps, t0, a.vae_minutes)
        if frac >= 1: break
        lr = a.vae_lr * min(1.0, (step + 1) / a.warmup) * 0.5 * (1 + math.cos(math.pi * frac))
        for g in opt.param_groups: g['lr'] = lr
        clips = [sample_clip(eps, 0 if step % 3 == 0 else 1, rng) for _ in range(a.vae_batch)]
        T = min(c[0].shape[1] for c in clips)
        high = torch.stack([c[0][:, :T] for c in clips]); wr = torch.stack([c[1][:, :, :T] for c in clips])
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=a.amp == 'bf16'):
            mu, lv = canvas_latents(vae, high, wr)
            lv = lv.float().clamp(-30, 20)
            z = mu.float() + torch.randn_like(mu.float()) * torch.exp(0.5 * lv) * a.vae_sample
            rec = vae_decode(vae, z).float()
        target = canvas_pixels(high, wr)
        l_rec = Fn.mse_loss(rec, target)
        l_kl = 0.5 * (mu.float() ** 2 + lv.exp() - 1 - lv).mean()
        clipped_step(opt, vae.parameters(), l_rec + a.vae_kl * l_kl)
        hist.append((step, l_rec.item(), l_kl.item()))
        bar.update(1); bar.set_postfix(rec=f'{l_rec.item():.4f}', kl=f'{l_kl.item():.3f}')
        if step % 50 == 0:
            log(f'[vae] step {step} rec {l_rec.item():.5f} kl {l_kl.item():.4f} lr {lr:.2e} {time.time()-t0:.0f}s', fh)
    bar.close()
    log(f'[vae] done: {len(hist)} steps in {time.time()-t0:.0f}s, final rec {np.mean([h[1] for h in hist[-20:]]):.5f}', fh)
    return vae, hist


@torch.no_grad()
def encode_episodes(vae, peps, batch=16):
    """Unnormalised mu of every padded episode, [48, N, lh, lw], in f32 (as fare encodes)."""
    # Episodes are encoded in batches padded at the end with their last frame: the encoder is
    # causal, so the padding changes no latent that is kept.
    out = [None] * len(peps)
    order = sorted(range(len(peps)), key=lambda i: peps[i]['views'][0].shape[0])
    for s in range(0, len(order), batch):
        idx = order[s:s + batch]
        K = max(peps[i]['views'][0].shape[0] for i in idx)
        pad = lambda v: torch.cat([v, v[-1:].expand(K - v.shape[0], -1, -1, -1)]) if v.shape[0] < K else v
        high = torch.stack([to_pixels(pad(peps[i]['views'][0])) for i in idx])
        wr = torch.stack([torch.stack([to_pixels(pad(peps[i]['views'][1])), to_pixels(pad(peps[i]['views'][2]))])
                          for i in idx])
        mu, _ = canvas_latents(vae, high, wr)
        for b, i in enumerate(idx):
            n = 1 + (peps[i]['views'][0].shape[0] - 1) // 4
            out[i] = mu[b, :, :n].float().contiguous()
    return out


@torch.no_grad()
def encode_streams(vae, eps, A, F, tqdm, batch=16):
    """Every VAE stream training uses: per episode the whole demo (one stream from keyframe 0)
    and, per restart point j, the demo from keyframe 4j on a restarted stream (o_t encoded as a
    first frame, then groups of 4: what fare's encoder gives a Prefix or a Reset). Returns
    per episode {j: (mu [48,N,lh,lw], padded episode without its views)}, j = 0 the whole demo.
    Streams are padded and encoded a batch at a time (the padded views are not kept)."""
    jobs = [(e, j) for e, ep in enumerate(eps) for j in [0] + restart_points(ep, A, F)]
    jobs.sort(key=lambda ej: eps[ej[0]]['views'][0].shape[0] - 4 * ej[1])
    out = [dict() for _ in eps]
    bar = tqdm(total=len(jobs), desc='encode streams', dynamic_ncols=True)
    for s in range(0, len(jobs), batch):
        part = jobs[s:s + batch]
        peps = [pad_episode(suffix(eps[e], j), A, F) for e, j in part]
        mus = encode_episodes(vae, peps, batch=batch)
        for (e, j), p, mu in zip(part, peps, mus):
            p.pop('views')
            out[e][j] = (mu.half(), p)
        bar.update(len(part))
    bar.close()
    return out, len(jobs)


# ----------------------------------------------------------------------------------------------
# transformer
def episode_tensors(lat, acts, codec, A, F):
    """Normalised latents [48,N,lh,lw] and actions [30,N,A,1] (frame 0 zeros) of one episode."""
    N = lat.shape[1]
    ex = acts.T.reshape(16, N - 1, A)                 # [16, N-1, A] robot units
    an = codec.normalize(ex)[0]                      # [30, N-1, A, 1]
    an = torch.cat([torch.zeros(30, 1, A, 1), an], 1)
    return lat, an


FORMS = ('continue', 'prefix', 'reset')


class Stream:
    """One encoded VAE stream of a demo, ready for the training sequence: normalised latents
    [48,N,lh,lw] (f16 in memory), actions [30,N,A,1] (frame 0 zeros), chunks, and per latent
    frame whether a push moved it (kept out of the loss)."""

    def __init__(self, mu, p, mean, std, codec, A, F):
        self.lat = ((mu.float() - mean.view(-1, 1, 1, 1)) / std.view(-1, 1, 1, 1)).half()
        _, an = episode_tensors(self.lat, p['actions'], codec, A, F)
        self.an = an
        self.n = p['n_chunks']
        self.pushed = p['frame_pushed']
        self.actions = p['actions']


def form_pieces(form, whole, restarts, anchor=None, j=None):
    """The training sequence of one history form with its draw fixed, as chunk-aligned pieces
    [(stream, first chunk, chunks)] and the pinned flag per chunk (see `history_sequence`)."""
    if form == 'continue':
        return [(whole, 0, whole.n)], [True] + [False] * (whole.n - 1)
    r = restarts[j]
    if form == 'reset':
        return [(r, 0, r.n)], [True] + [False] * (r.n - 1)
    if form == 'prefix':
        return [(whole, 0, anchor + 1), (r, 0, r.n)], [True] + [False] * anchor + [True] + [False] * (r.n - 1)
    raise ValueError(f'history form {form!r}')


def history_sequence(form, whole, restarts, rng, F):
    """One training sequence of a history form, as chunk-aligned pieces [(stream, first chunk,
    chunks)], the pinned flag per chunk, and what was drawn ({form, anchor, j}):
    - continue: the whole demo (chunk 0 pinned: o_0);
    - reset: the demo from a restart point j on its restarted stream, chunk 0 pinned (o_t at
      position 0, timestep 0), as fare's Reset builds it;
    - prefix: the demo's chunks 0..=i (the kept prefix, anchor i), then the demo from a restart
      point j at or after the prefix's end (a gap of zero or more latent frames: the chunks a
      Prefix drops) on its restarted stream, pinned at the position right after the prefix:
      fare's Prefix truncates to chunks 0..=i and pins o_t at frame (i+1)*F.
    A form that the demo is too short for falls back to the next simpler one."""
    js = sorted(restarts)
    if form == 'prefix':
        # chunk i of the whole demo ends at keyframe 4 + 8i = 4(1 + F*i)
        options = [(i, j) for i in range(whole.n - 1) for j in js if j >= 1 + F * i]
        if options:
            i = rng.choice(sorted({o[0] for o in options}))
            j = rng.choice([o[1] for o in options if o[0] == i])
            return (*form_pieces('prefix', whole, restarts, i, j), {'form': 'prefix', 'anchor': i, 'j': j})
        form = 'reset'
    if form == 'reset' and js:
        j = rng.choice(js)
        return (*form_pieces('reset', whole, restarts, j=j), {'form': 'reset', 'j': j})
    return (*form_pieces('continue', whole, restarts), {'form': 'continue'})


def make_batch(seqs, gen, run):
    """Packs training sequences into one batch, padded with trailing chunks (the block mask keeps
    padding out of every real chunk's context), and draws noise and timesteps per chunk. Loss
    weights per latent frame: 0 for padding, for a pinned chunk's frame 0 and for pushed frames."""
    F, A = run['frame_chunk_size'], run['action_per_frame']
    B = len(seqs)
    n_max = max(len(pinned) for _, pinned, _ in seqs)
    lh, lw = run['lat_h'], run['lat_w']
    lat = torch.zeros(B, 48, n_max * F, lh, lw)
    act = torch.zeros(B, 30, n_max * F, A, 1)
    pin = torch.zeros(B, n_max, dtype=torch.bool)
    w = torch.zeros(B, n_max * F)
    for b, (pieces, pinned, _) in enumerate(seqs):
        o = 0
        for st, c0, nc in pieces:
            f0, f1 = c0 * F, (c0 + nc) * F
            lat[b, :, o:o + f1 - f0] = st.lat[:, f0:f1].float()
            act[b, :, o:o + f1 - f0] = st.an[:, f0:f1]
            w[b, o:o + f1 - f0] = (~st.pushed[f0:f1]).float()
            o += f1 - f0
        pin[b, :len(pinned)] = torch.tensor(pinned)
        for c, pc in enumerate(pinned):
            if pc:
                w[b, c * F] = 0
                act[b, :, c * F] = 0
    shift = lambda u, s: s * u / (1 + (s - 1) * u)
    sv = shift(torch.rand(B, n_max, generator=gen), run['video_shift'])
    sa = shift(torch.rand(B, n_max, generator=gen), run['action_shift'])
    ev = torch.randn(lat.shape, generator=gen); ea = torch.randn(act.shape, generator=gen)
    mask30 = torch.zeros(30, dtype=torch.bool); mask30[run['used_action_channel_ids']] = True
    ea = ea * mask30.view(1, 30, 1, 1, 1)
    svf = sv.repeat_interleave(F, 1).view(B, 1, n_max * F, 1, 1)
    saf = sa.repeat_interleave(F, 1).view(B, 1, n_max * F, 1, 1)
    nv = (1 - svf) * lat + svf * ev
    na = (1 - saf) * act + saf * ea
    return (lat, act, nv, na, sv * lb.NUM_TRAIN_TIMESTEPS, sa * lb.NUM_TRAIN_TIMESTEPS, ev - lat, ea - act,
            w, pin, mask30)


def sequence_loss(model, batch, text, mask, run):
    lat, act, nv, na, tv, ta, tgt_v, tgt_a, w, pin, mask30 = batch
    F, A = run['frame_chunk_size'], run['action_per_frame']
    lh, lw = run['lat_h'], run['lat_w']
    n = pin.shape[1]
    groups = lb.build_groups(lat, act, nv, na, tv, ta, F, A, pin, model.patch)
    outs = model.forward_sequence(groups, text.expand(lat.shape[0], -1, -1), mask)
    pv = torch.cat([lb.unpatchify(outs[4 * c + 2], F, lh, lw, 48, model.patch) for c in range(n)], 2)
    pa = torch.cat([lb.action_untokens(outs[4 * c + 3], F) for c in range(n)], 2)
    ev = ((pv - tgt_v) ** 2).sum((1, 3, 4))                  # [B, N]
    ea = ((pa - tgt_a) ** 2)[:, mask30].sum((1, 3, 4))       # [B, N]
    ws = w.sum().clamp_min(1)
    return (ev * w).sum() / (ws * 48 * lh * lw), (ea * w).sum() / (ws * int(mask30.sum()) * A)


@torch.no_grad()
def evaluate(model, run, text, items, codec, seed, fh, tag):
    """Closed loop over held-out demos with the cached chunk procedure (the function fare runs),
    fed the demo's real latents and executed actions: per chunk, the sampled actions vs the demo's
    (normalised units, used channels) and the imagined vs real latents. `items` are streams
    (whole demos, or demo suffixes on a restarted stream: a Reset)."""
    model.eval()
    F, A = run['frame_chunk_size'], run['action_per_frame']
    dev = next(model.parameters()).device
    g = torch.Generator().manual_seed(seed)
    errs_a, errs_v, base_a = [], [], []
    for st in items:
        lat, an, n = st.lat.float().to(dev), st.an.to(dev), st.n
        s = lb.ChunkSampler(model, run, text)
        for c in range(n):
            fs = c * F
            nvd = torch.randn(1, 48, F, run['lat_h'], run['lat_w'], generator=g).to(dev)
            nac = torch.randn(1, 30, F, A, 1, generator=g).to(dev)
            plat, pact, _ = s.generate(nvd, nac, lat[None, :, :1] if c == 0 else None)
            real_a = an[None, :, fs:fs + F]
            f0 = 1 if c == 0 else 0
            m = codec.mask.to(dev)
            errs_a.append(((pact - real_a)[:, m][:, :, f0:] ** 2).mean().item())
            base_a.append(((real_a - an[None, :, max(fs - 1, 0):max(fs - 1, 0) + 1, -1:].expand_as(real_a))[:, m][:, :, f0:] ** 2).mean().item())
            errs_v.append(((plat - lat[None, :, fs:fs + F])[:, :, f0:] ** 2).mean().item())
            ex = codec.denormalize(an[None, :, fs:fs + F].cpu())
            s.construct(lat[None, :, fs + (1 if c == 0 else 0):fs + F], ex.to(dev))
    model.train()
    r = {'action_mse': float(np.mean(errs_a)), 'hold_last_action_mse': float(np.mean(base_a)),
         'video_mse': float(np.mean(errs_v)), 'chunks': len(errs_a)}
    log(f'[eval {tag}] held-out closed loop (cached chunk procedure, {r["chunks"]} chunks): action mse '
        f'{r["action_mse"]:.4f} (hold-last-action baseline {r["hold_last_action_mse"]:.4f}), '
        f'imagined-latent mse {r["video_mse"]:.4f}', fh)
    return r


def save_atomic(obj, path):
    tmp = path + '.tmp'
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train_transformer(a, run, cfg, text, train_eps, fh, tqdm, eval_fn, dev, amp):
    """Flow matching over sampled history forms. The learning-rate schedule follows the step
    count (warm-up, cosine to 10%), so an interrupted run resumed from its state (--resume)
    takes the same steps as an uninterrupted one; `--minutes` caps this invocation's wall time
    (the state is saved, and a later --resume continues)."""
    torch.manual_seed(a.seed)
    model = lb.LingBot(cfg)
    with torch.no_grad():  # zero-init the output heads (diffusion transformer practice)
        for lin in (model.proj_out, model.action_proj_out):
            lin.weight.mul_(0.1); lin.bias.zero_()
    if a.init_transformer:
        init = lb.LingBot.load(os.path.join(a.init_transformer, 'transformer'))
        if init.cfg != model.cfg:
            raise ValueError(f'--init-transformer {a.init_transformer}: its config {init.cfg} is not this run\'s {model.cfg}')
        model.load_state_dict(init.state_dict())
        log(f'[transformer] initialised from {a.init_transformer}/transformer', fh)
    model.to(dev)
    n = sum(p.numel() for p in model.parameters())
    log(f'[transformer] {cfg["num_layers"]} layers x width {cfg["num_attention_heads"]*cfg["attention_head_dim"]} '
        f'({cfg["num_attention_heads"]} heads x {cfg["attention_head_dim"]}), ffn {cfg["ffn_dim"]}, patch '
        f'{cfg["patch_size"]}: {n/1e6:.2f}M params; {len(train_eps)} train demos; device {dev}, amp {amp}', fh)
    F, A = run['frame_chunk_size'], run['action_per_frame']
    vt = F * (run['lat_h'] // model.patch[0]) * (run['lat_w'] // model.patch[1])
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=0.01, betas=(0.9, 0.99))
    gen = torch.Generator().manual_seed(a.seed + 7)
    rng = random.Random(a.seed + 3)
    mix = a.mix
    forms, weights = list(mix), [mix[k] for k in mix]
    hist, counts, start, elapsed = [], {k: 0 for k in FORMS}, 0, 0.0
    state_path = os.path.join(a.resume, 'state.pt') if a.resume else None
    if state_path and os.path.exists(state_path):
        st = torch.load(state_path, weights_only=False)
        model.load_state_dict(st['model']); opt.load_state_dict(st['opt'])
        gen.set_state(st['gen']); rng.setstate(st['rng']); torch.set_rng_state(st['torch_rng'])
        hist, counts, start, elapsed = st['hist'], st['counts'], st['step'], st['elapsed']
        log(f'[transformer] resumed from {state_path} at step {start} ({elapsed/60:.1f} min trained)', fh)

    def save_state(step):
        if state_path:
            save_atomic({'model': model.state_dict(), 'opt': opt.state_dict(), 'gen': gen.get_state(),
                         'rng': rng.getstate(), 'torch_rng': torch.get_rng_state(), 'hist': hist,
                         'counts': counts, 'step': step, 'elapsed': elapsed + time.time() - t0,
                         'args': vars(a)}, state_path)
    masks = {}
    t0 = time.time(); last_save = t0
    bar = tqdm(total=a.steps, initial=start, desc='transformer', dynamic_ncols=True)
    step = start
    stopped = False
    while step < a.steps:
        if a.minutes and time.time() - t0 >= 60 * a.minutes:
            stopped = True; break
        if a.stop_at_step and step >= a.stop_at_step:
            stopped = True; break
        frac = step / a.steps
        lr = a.lr * min(1.0, (step + 1) / a.warmup) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
        for g_ in opt.param_groups: g_['lr'] = lr
        seqs = []
        for _ in range(a.batch):
            e = train_eps[rng.randrange(len(train_eps))]
            form = rng.choices(forms, weights)[0]
            seq = history_sequence(form, e['whole'], e['restarts'], rng, F)
            counts[seq[2]['form']] += 1
            seqs.append(seq)
        nb = max(len(sq[1]) for sq in seqs)
        if nb not in masks:
            masks[nb] = lb.sequence_mask(nb, vt, F * A).to(dev)
        batch = [t.to(dev) for t in make_batch(seqs, gen, run)]
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp == 'bf16'):
            lv, la = sequence_loss(model, batch, text, masks[nb], run)
        clipped_step(opt, model.parameters(), lv + a.action_weight * la)
        hist.append((step, lv.item(), la.item()))
        bar.update(1); bar.set_postfix(video=f'{lv.item():.4f}', action=f'{la.item():.4f}')
        if step % 50 == 0:
            log(f'[transformer] step {step} video {lv.item():.5f} action {la.item():.5f} lr {lr:.2e} '
                f'{elapsed + time.time()-t0:.0f}s', fh)
        step += 1
        if a.eval_every and step % a.eval_every == 0:
            eval_fn(model, f'step {step}')
        if state_path and time.time() - last_save >= 60 * a.checkpoint_minutes:
            save_state(step); last_save = time.time()
    bar.close()
    save_state(step)
    elapsed += time.time() - t0
    log(f'[transformer] {"stopped" if stopped else "done"}: step {step} of {a.steps} ({elapsed:.0f}s trained), final video '
        f'{np.mean([h[1] for h in hist[-20:]]):.5f} action {np.mean([h[2] for h in hist[-20:]]):.5f}; '
        f'sequences by form {counts}', fh)
    return model, hist, counts, stopped, elapsed


# ----------------------------------------------------------------------------------------------
def toml_list(v):
    return '[' + ', '.join(repr(float(x)) if isinstance(x, float) else str(x) for x in v) + ']'


def write_fare_toml(out, run, meta, text_len, instruction):
    abs_out = os.path.abspath(out)
    cams = meta['cameras']
    views = ',\n'.join(f'  {{ name = "{FARE_CAMERAS[i]}", height = {c["height"]}, width = {c["width"]} }}'
                       for i, c in enumerate(cams))
    r = run
    text = f"""# Written by training/train.py: serves this trained `bench` checkpoint (LingBot-VA
# architecture at bench sizes) through the checkpoint loader.
#   fare serve --config {abs_out}/fare.toml
# Instruction the model was trained on: "{instruction}" (precomputed embedding).

[model]
source = "dir"
dir = "{abs_out}"
text_embeddings = "{abs_out}/text_embeddings.safetensors"

[model.run]
lat_h = {r['lat_h']}
lat_w = {r['lat_w']}
frame_chunk_size = {r['frame_chunk_size']}
action_per_frame = {r['action_per_frame']}
video_steps = {r['video_steps']}
video_shift = {float(r['video_shift'])}
action_steps = {r['action_steps']}
action_shift = {float(r['action_shift'])}
guidance = {float(r['guidance'])}
action_guidance = {float(r['action_guidance'])}
attn_window = {r['attn_window']}
text_len = {text_len}
used_action_channel_ids = {toml_list(r['used_action_channel_ids'])}
norm_q01 = {toml_list(r['norm_q01'])}
norm_q99 = {toml_list(r['norm_q99'])}

[cameras]
layout = "robotwin"
temporal_compression = 4
views = [
{views},
]

[actions]
# fare-sim's expert acts in absolute end-effector poses (no initial-pose offsets).
frame = "absolute"

[progress.goal]
height = 16
width = 16
"""
    open(os.path.join(out, 'fare.toml'), 'w').write(text)


def plot(out, vae_hist, tf_hist):
    """loss_curves.png: the VAE's reconstruction (when this run trained one) and the
    transformer's flow losses, smoothed over 20 steps."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    panels = (['vae'] if vae_hist else []) + (['transformer'] if tf_hist else [])
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(5 * max(len(panels), 1), 3.6), squeeze=False)
    sm = lambda y, k=20: np.convolve(y, np.ones(k) / k, mode='valid') if len(y) > k else np.array(y)
    for ax, what in zip(axes[0], panels):
        if what == 'vae':
            ax.semilogy(sm([h[1] for h in vae_hist]), label='reconstruction mse')
            ax.set_title('VAE')
        else:
            ax.semilogy(sm([h[1] for h in tf_hist]), label='video flow loss')
            ax.semilogy(sm([h[2] for h in tf_hist]), label='action flow loss')
            ax.set_title('transformer (flow matching)')
        ax.set_xlabel('step'); ax.legend()
    fig.tight_layout(); fig.savefig(os.path.join(out, 'loss_curves.png'), dpi=80); plt.close(fig)


def parse_mix(v):
    """`continue=0.4,prefix=0.3,reset=0.3` -> fractions of the sampled training sequences."""
    out = {}
    for part in v.split(','):
        k, _, x = part.partition('=')
        k = k.strip()
        if k not in FORMS:
            raise argparse.ArgumentTypeError(f'--mix: unknown history form {k!r} (expected {", ".join(FORMS)})')
        try:
            out[k] = float(x)
        except ValueError:
            raise argparse.ArgumentTypeError(f'--mix: {k}={x!r} is not a number')
        if not (out[k] >= 0 and math.isfinite(out[k])):
            raise argparse.ArgumentTypeError(f'--mix: {k}={x} must be >= 0')
    if sum(out.values()) <= 0:
        raise argparse.ArgumentTypeError('--mix: the fractions sum to 0')
    t = sum(out.values())
    return {k: x / t for k, x in out.items()}


def cpu_bf16():
    """Whether this CPU has bf16 dot products (AMX or AVX512-BF16): bf16 autocast pays there."""
    try:
        flags = open('/proc/cpuinfo').read()
    except OSError:
        return False
    return 'amx_bf16' in flags or 'avx512_bf16' in flags


def seed_ranges(seeds):
    """Sorted seeds -> [[first, last], ...] runs of consecutive seeds."""
    out = []
    for x in sorted(set(seeds)):
        if out and x == out[-1][1] + 1:
            out[-1][1] = x
        else:
            out.append([x, x])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--data', required=True, nargs='+', help='one or more recorded datasets (same cameras)')
    ap.add_argument('--out', required=True)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--max-episodes', type=int, default=0, help='per dataset (0: all)')
    ap.add_argument('--holdout', type=int, default=4, help='episodes kept out of training for evaluation')
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--warmup', type=int, default=50, help='linear learning-rate warm-up steps (both stages)')
    ap.add_argument('--device', default='cpu', help='cpu or cuda (same outputs and checkpoint layout)')
    ap.add_argument('--amp', choices=['auto', 'none', 'bf16'], default='auto',
                    help='bf16 autocast (f32 master weights and optimiser). auto: bf16 on a CPU with AMX or '
                         'AVX512-BF16 and on CUDA, f32 elsewhere (bf16 is slower than f32 on a CPU without them)')
    ap.add_argument('--resume', help='folder of the resumable state (written every --checkpoint-minutes); '
                                     'when it holds one, training continues from it')
    ap.add_argument('--checkpoint-minutes', type=float, default=10)
    ap.add_argument('--stop-at-step', type=int, default=0,
                    help='stop (saving the resumable state) once this many steps are done: an interruption '
                         'on purpose, for the resume test')
    # VAE
    ap.add_argument('--vae-base', type=int, default=8); ap.add_argument('--vae-dec-base', type=int, default=12)
    ap.add_argument('--vae-res-blocks', type=int, default=1)
    ap.add_argument('--vae-steps', type=int, default=3000); ap.add_argument('--vae-minutes', type=float, default=14)
    ap.add_argument('--vae-batch', type=int, default=4); ap.add_argument('--vae-lr', type=float, default=1e-3)
    ap.add_argument('--vae-kl', type=float, default=1e-4); ap.add_argument('--vae-sample', type=float, default=1.0)
    ap.add_argument('--vae-from', help='reuse the vae/ of an earlier checkpoint instead of training one')
    # transformer
    ap.add_argument('--heads', type=int, default=3); ap.add_argument('--head-dim', type=int, default=48)
    ap.add_argument('--layers', type=int, default=4); ap.add_argument('--ffn', type=int, default=576)
    ap.add_argument('--text-dim', type=int, default=64); ap.add_argument('--text-len', type=int, default=8)
    ap.add_argument('--freq-dim', type=int, default=64)
    ap.add_argument('--patch', type=int, default=1, choices=[1, 2],
                    help='spatial patch of a video token (1: one token per latent pixel, so the 64x64 top view '
                         'has 4x4 tokens; 2: LingBot-VA\'s 2x2)')
    ap.add_argument('--init-transformer', help='start the transformer from this checkpoint folder\'s transformer/ '
                                               '(same architecture) instead of random weights, e.g. to train '
                                               'models/bench-v3 further; a --resume state takes precedence')
    ap.add_argument('--mix', type=parse_mix, default=parse_mix('continue=0.4,prefix=0.3,reset=0.3'),
                    help='fractions of the history forms among the training sequences')
    ap.add_argument('--steps', type=int, default=20000)
    ap.add_argument('--minutes', type=float, default=0, help='wall-clock cap of this invocation (0: none)')
    ap.add_argument('--batch', type=int, default=8); ap.add_argument('--lr', type=float, default=5e-4)
    ap.add_argument('--action-weight', type=float, default=1.0)
    ap.add_argument('--eval-every', type=int, default=0)
    # chunk procedure at inference
    ap.add_argument('--video-steps', type=int, default=8); ap.add_argument('--action-steps', type=int, default=10)
    ap.add_argument('--window-chunks', type=int, default=24,
                    help='chunks the KV cache holds (attn_window/2); the bench preset: 24')
    a = ap.parse_args()
    from tqdm import tqdm
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed); random.seed(a.seed); np.random.seed(a.seed)
    dev = torch.device(a.device)
    if dev.type == 'cuda' and not torch.cuda.is_available():
        sys.exit('--device cuda: no CUDA device is available to PyTorch')
    amp = a.amp if a.amp != 'auto' else ('bf16' if (dev.type == 'cuda' or cpu_bf16()) else 'none')
    os.makedirs(a.out, exist_ok=True)
    if a.resume:
        os.makedirs(a.resume, exist_ok=True)
    fh = open(os.path.join(a.out, 'train_log.txt'), 'a' if a.resume else 'w')
    T0 = time.time()
    log(f'train.py {" ".join(sys.argv[1:])}', fh)
    meta, eps = load_datasets(a.data, a.max_episodes or None)
    A = meta.get('action_per_frame', 16); F = 2
    cams = meta['cameras']
    th, tw = cams[0]['height'], cams[0]['width']
    if any(c['height'] * 2 != th or c['width'] * 2 != tw for c in cams[1:]):
        raise ValueError('meta.json cameras: the robotwin layout needs the wrists at half the top size')
    lat_h, lat_w = th * 3 // 2 // 16, tw // 16
    if lat_h % a.patch or lat_w % a.patch:
        raise ValueError(f'--patch {a.patch}: the latent canvas {lat_h}x{lat_w} is not a multiple of it')
    peps = [pad_episode(e, A, F) for e in eps]
    steps = [p['steps'] for p in peps]
    seeds = [e['seed'] for e in eps if e['seed'] is not None]
    n_pushed = sum(bool(e['pushed'].any()) for e in eps)
    n_displaced = sum(e['displaced'] for e in eps)
    log(f'[data] {len(eps)} successful episodes from {", ".join(a.data)} ({n_displaced} displaced starts, '
        f'{n_pushed} pushed); steps min/mean/max {min(steps)}/{np.mean(steps):.0f}/{max(steps)}; '
        f'chunks per episode up to {max(p["n_chunks"] for p in peps)}; canvas {th*3//2}x{tw} -> latent {lat_h}x{lat_w}; '
        f'seeds {seed_ranges(seeds)}', fh)
    idx = list(range(len(peps)))
    random.Random(a.seed).shuffle(idx)
    hold = idx[:a.holdout] if len(idx) > a.holdout + 1 else idx[:1]
    train_idx = [i for i in idx if i not in hold] or hold
    used = lb.ROBOTWIN_USED
    q01, q99, widened = fit_quantiles([peps[i] for i in train_idx], used)
    log(f'[data] action quantiles fitted on {len(train_idx)} episodes; channels widened to {MIN_QUANTILE_RANGE}: {widened}', fh)
    n_max = max(p['n_chunks'] for p in peps)
    win = max(a.window_chunks, 2 * n_max + 1)
    if win != a.window_chunks:
        log(f'[data] sequences need up to {2 * n_max} chunks: the cache window grows to {win} chunks', fh)
    run = {'lat_h': lat_h, 'lat_w': lat_w, 'frame_chunk_size': F, 'action_per_frame': A,
           'video_steps': a.video_steps, 'video_shift': 5.0, 'action_steps': a.action_steps, 'action_shift': 1.0,
           'guidance': 1.0, 'action_guidance': 1.0, 'attn_window': 2 * win,
           'used_action_channel_ids': used, 'norm_q01': q01, 'norm_q99': q99}
    codec = lb.ActionCodec(used, q01, q99)

    # VAE (a resumed run reuses the one its first invocation wrote)
    vae_hist = []
    vae_dir = a.vae_from and os.path.join(a.vae_from, 'vae')
    if a.resume and os.path.exists(os.path.join(a.resume, 'vae', 'config.json')):
        vae_dir = os.path.join(a.resume, 'vae')
        vae_hist = json.load(open(os.path.join(a.resume, 'vae_history.json')))
    if vae_dir:
        from diffusers import AutoencoderKLWan
        vae = AutoencoderKLWan.from_pretrained(vae_dir)
        log(f'[vae] reused {vae_dir}', fh)
        mean = torch.tensor(vae.config.latents_mean); std = torch.tensor(vae.config.latents_std)
    else:
        vae, vae_hist = train_vae(a, [peps[i] for i in train_idx], fh, tqdm)
    vae.eval()
    t1 = time.time()
    if not vae_dir:
        mus = encode_episodes(vae, peps)
        allmu = torch.cat([m.flatten(1) for m in mus], 1)
        mean, std = allmu.mean(1), allmu.std(1).clamp_min(1e-3)
        vae.register_to_config(latents_mean=mean.tolist(), latents_std=std.tolist())
        if a.resume:
            vae.save_pretrained(os.path.join(a.resume, 'vae'), safe_serialization=True)
            json.dump(vae_hist, open(os.path.join(a.resume, 'vae_history.json'), 'w'))
    with torch.no_grad():
        hp, wp = episode_pixels(peps[hold[0]])
        mu, _ = canvas_latents(vae, hp, wp)
        rec_hold = Fn.mse_loss(vae_decode(vae, mu).clamp(-1, 1), canvas_pixels(hp, wp)).item()
    vae.save_pretrained(os.path.join(a.out, 'vae'), safe_serialization=True)
    for p in peps:
        p.pop('views')
    # every stream: whole demos and restarted suffixes (cached in the resume folder)
    cache = os.path.join(a.resume, 'streams.pt') if a.resume else None
    if cache and os.path.exists(cache):
        streams, n_streams = torch.load(cache, weights_only=False)
    else:
        streams, n_streams = encode_streams(vae, eps, A, F, tqdm)
        if cache:
            save_atomic((streams, n_streams), cache)
    log(f'[vae] held-out episode reconstruction mse {rec_hold:.5f} (pixels in [-1,1]); {n_streams} streams '
        f'({len(eps)} whole demos, {n_streams - len(eps)} restarted suffixes) encoded in {time.time()-t1:.0f}s', fh)
    demos = []
    for e, st in enumerate(streams):
        ss = {j: Stream(mu, p, mean, std, codec, A, F) for j, (mu, p) in st.items()}
        demos.append({'whole': ss[0], 'restarts': {j: x for j, x in ss.items() if j}})
    del streams
    for e in eps:
        e.pop('views')

    # text
    cfg = lb.wan_config(a.heads, a.head_dim, a.layers, a.ffn, a.text_dim, a.freq_dim, patch=(a.patch, a.patch))
    gt = torch.Generator().manual_seed(a.seed + 11)
    text = torch.randn(1, a.text_len, a.text_dim, generator=gt)
    instruction = ' '.join(meta['instruction'].split())
    save_file({instruction: text[0].contiguous(), WARM_UP_INSTRUCTION: text[0].clone().contiguous(),
               '': torch.zeros(1, a.text_dim)}, os.path.join(a.out, 'text_embeddings.safetensors'))

    train_eps = [demos[i] for i in train_idx]
    hold_items = [demos[i]['whole'] for i in hold]
    # held-out Resets: each held-out demo restarted half-way
    hold_resets = [d['restarts'][sorted(d['restarts'])[len(d['restarts']) // 2]] for d in (demos[i] for i in hold)
                   if d['restarts']]

    def eval_fn(m, tag):
        mc = m if dev.type == 'cpu' else copy.deepcopy(m).cpu()
        r = evaluate(mc, run, text, hold_items, codec, a.seed, fh, tag)
        r['reset'] = evaluate(mc, run, text, hold_resets, codec, a.seed, fh, tag + ', reset form') if hold_resets else None
        return r
    model, tf_hist, counts, stopped, train_secs = train_transformer(a, run, cfg, text.to(dev), train_eps, fh, tqdm,
                                                                   eval_fn, dev, amp)
    if stopped and a.resume:
        log(f'[done] stopped at step {len(tf_hist)} of {a.steps}: continue with the same command (--resume {a.resume})', fh)
        return
    model = model.cpu()
    model.save(os.path.join(a.out, 'transformer'))
    ev = eval_fn(model, 'final')
    ev_train = evaluate(model, run, text, [d['whole'] for d in train_eps[:len(hold_items)]], codec, a.seed, fh,
                        'train subset')
    write_fare_toml(a.out, run, meta, a.text_len, instruction)
    plot(a.out, vae_hist, tf_hist)
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(a.out) for f in fs)
    stats = {'command': 'python training/train.py ' + ' '.join(sys.argv[1:]), 'seed': a.seed,
             'data': a.data, 'episodes': len(eps), 'train_episodes': len(train_idx),
             'training_seeds': seed_ranges(seeds), 'displaced_start_episodes': n_displaced,
             'pushed_episodes': n_pushed, 'streams': n_streams,
             'history_mix': a.mix, 'sequences_by_form': counts, 'device': str(dev), 'amp': amp,
             'transformer_train_seconds': train_secs, 'holdout_episodes': [peps[i].get('steps') for i in hold],
             'holdout_files': [eps[i]['file'] for i in hold], 'steps_per_episode': {'min': min(steps), 'mean': float(np.mean(steps)), 'max': max(steps)},
             'norm_q01': q01, 'norm_q99': q99, 'widened_channels': widened, 'run': run, 'transformer': cfg,
             'vae_final_rec_mse': float(np.mean([h[1] for h in vae_hist[-20:]])) if vae_hist else None,
             'vae_holdout_rec_mse': rec_hold,
             'transformer_final_video_loss': float(np.mean([h[1] for h in tf_hist[-20:]])),
             'transformer_final_action_loss': float(np.mean([h[2] for h in tf_hist[-20:]])),
             'transformer_steps': len(tf_hist), 'vae_steps': len(vae_hist),
             'eval_holdout': ev, 'eval_train_subset': ev_train, 'instruction': instruction,
             'text_embedding': f'fixed random N(0,1) [{a.text_len},{a.text_dim}] from seed {a.seed + 11}',
             'train_seconds': time.time() - T0, 'checkpoint_bytes': size}
    json.dump(stats, open(os.path.join(a.out, 'stats.json'), 'w'), indent=1)
    json.dump({'vae': vae_hist, 'transformer': [list(h) for h in tf_hist]}, open(os.path.join(a.out, 'loss_history.json'), 'w'))
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(a.out) for f in fs)
    log(f'[done] {time.time()-T0:.0f}s in all; checkpoint {a.out}: {size/1e6:.1f} MB', fh)


if __name__ == '__main__':
    main()
