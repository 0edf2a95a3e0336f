"""The LingBot-VA transformer and its chunk procedure in plain PyTorch: fare's independent
reference implementation, written from the design notes (not from the reference code).

Four uses, one implementation (and a matmul probe):
  check --fixture DIR      run a parity fixture's cases (crates/fare-wam/tests/fixtures/lingbot-va-tiny)
                           and compare every output with the recorded reference outputs; this is
                           what shows that this file computes the reference function (~1e-6).
  time --ckpt DIR          time the chunk procedure on a checkpoint folder (transformer/ with
                           config.json + safetensors under the reference names), e.g. one that
                           `fare init-tiny --preset small` (seed 0, the weights `fare bench` times)
                           wrote: the PyTorch side of fare's side-by-side speed comparison. The cost
                           does not depend on the values, so the inputs are random.
  make-fixture             write a fixture for a run the reference fixture does not cover
                           (crates/fare-wam/tests/fixtures/make_fixture.py calls this).
  yardstick --fixture DIR  run a fixture's cases in bf16 (bf16 weights for every linear layer,
                           CPU autocast, as `time --bf16`) and write DIR/bf16_yardstick.json:
                           per output tensor, the error PyTorch's own bf16 run makes against the
                           f32 reference. `fare check-parity --dtype bf16` holds fare's bf16
                           error to 1.5x of it (--weights DIR: a fixture that borrows another's
                           transformer/, e.g. lingbot-va-tiny-evict).
  matmul                   PyTorch's own matmul speed in f32 and bf16 on this machine (best of up to 5,
                           GFLOP/s), for the shapes of docs/results/performance.md's bf16 table:
                           what the CPU's bf16 units (AMX, AVX512-BF16, or none) give before any
                           fare kernel is judged against them.

Conventions (docs/design/spec.md §2): keys are cached after QK-RMSNorm and RoPE (RoPE in
float64), a pass attends to every valid cache entry plus its own tokens with no mask, partial
eviction of an entry drops its earliest tokens, and "predicted" entries are dropped before
cache construction from the real observation.

Needs torch and safetensors (pip install torch safetensors). CI does not run it.
"""
import argparse
import glob
import json
import os
import time

import torch
import torch.nn.functional as Fn
from safetensors.torch import load_file, save_file

PRED, REAL = 1, 2

# RoboTwin's channel map and quantile statistics (the `small` preset's defaults).
ROBOTWIN_USED = [0, 1, 2, 3, 4, 5, 6, 28, 7, 8, 9, 10, 11, 12, 13, 29]
ROBOTWIN_Q01 = [-0.0617, -3.7e-05, -0.0878, -1, -1, -1, -1, -0.3547, -1.3e-06, -0.1198, -1, -1, -1, -1] + [0.0] * 16
ROBOTWIN_Q99 = [0.3463, 0.3997, 0.1475, 1, 1, 1, 1, 0.0342, 0.3914, 0.1792, 1, 1, 1, 1] + [0.0] * 14 + [1.0, 1.0]


def load_weights(root):
    """The transformer's config and float32 weights of a checkpoint or fixture folder."""
    cfg = json.load(open(os.path.join(root, 'transformer', 'config.json')))
    W = {}
    for f in sorted(glob.glob(os.path.join(root, 'transformer', '*.safetensors'))):
        W.update({k: v.float() for k, v in load_file(f).items()})
    return cfg, W


def schedule(n, shift):
    """Shifted flow-matching sigmas over linspace(1, 0, n + 1) without its last element."""
    s = torch.linspace(1, 0, n + 1, dtype=torch.float64)[:-1]
    return (shift * s / (1 + (shift - 1) * s)).tolist()


class Transformer:
    """One forward pass = video tokens or action tokens, with a per-layer KV cache of entries
    [k, v, kind, tag] (kind 0 = not written, PRED, REAL) under a token capacity."""

    def __init__(self, cfg, W, capacity):
        self.cfg, self.W, self.cap = cfg, W, capacity
        self.H = cfg['num_attention_heads']
        self.hd = cfg['attention_head_dim']
        self.dim = self.H * self.hd
        self.eps = cfg['eps']
        self.cache = [[] for _ in range(cfg['num_layers'])]
        self.events = []

    def lin(self, x, n):
        return Fn.linear(x, self.W[n + '.weight'], self.W[n + '.bias'])

    def ln(self, x, w=None, b=None):
        return Fn.layer_norm(x, (x.shape[-1],), w, b, self.eps)

    def rms(self, x, w):
        return Fn.rms_norm(x, (x.shape[-1],), w, self.eps)

    @staticmethod
    def gelu(x):
        return Fn.gelu(x, approximate='tanh')

    @staticmethod
    def timestep_embedding(t, n):
        half = n // 2
        e = t[:, None] * torch.exp(-torch.log(torch.tensor(10000.0)) * torch.arange(half) / half)[None]
        return torch.cat([torch.cos(e), torch.sin(e)], -1)

    def rope(self, pos):
        hd = self.hd
        f = hd - 2 * (hd // 3)
        bs = lambda d: 1.0 / (10000 ** (torch.arange(0, d, 2, dtype=torch.float64)[:d // 2] / d))
        ang = torch.cat([pos[:, 0:1] * bs(f), pos[:, 1:2] * bs(hd // 3), pos[:, 2:3] * bs(hd // 3)], -1)
        return torch.polar(torch.ones_like(ang), ang)[None, :, None]

    @staticmethod
    def apply_rope(x, fr):
        xc = torch.view_as_complex(x.double().reshape(*x.shape[:-1], -1, 2))
        return torch.view_as_real(xc * fr).flatten(3).to(x.dtype)

    @staticmethod
    def sdpa(q, k, v):
        return Fn.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)).transpose(1, 2)

    def make_room(self, entries, n, log):
        while self.cap - sum(e[0].shape[1] for e in entries) < n:
            need = n - (self.cap - sum(e[0].shape[1] for e in entries))
            e = entries[0]
            if e[0].shape[1] <= need:
                entries.pop(0)
                if log:
                    self.events.append(f'drop {e[3]}')
            else:
                e[0], e[1] = e[0][:, need:], e[1][:, need:]
                if log:
                    self.events.append(f'trim {need} of {e[3]}')

    def drop_predicted(self):
        for layer in self.cache:
            layer[:] = [e for e in layer if e[2] != PRED]

    def forward(self, tokens, t_tok, pos, text, mode, write=0, tag=''):
        W, H, hd, dim = self.W, self.H, self.hd, self.dim
        B, L, _ = tokens.shape
        ce = 'condition_embedder_action' if mode == 'action' else 'condition_embedder'
        x = self.lin(tokens, 'action_embedder' if mode == 'action' else 'patch_embedding_mlp')
        txt = self.lin(self.gelu(self.lin(text, 'condition_embedder.text_embedder.linear_1')),
                       'condition_embedder.text_embedder.linear_2')
        temb = self.lin(Fn.silu(self.lin(self.timestep_embedding(t_tok.reshape(-1), self.cfg['freq_dim']),
                                         ce + '.time_embedder.linear_1')), ce + '.time_embedder.linear_2')
        tproj = self.lin(Fn.silu(temb), ce + '.time_proj').reshape(B, L, 6, dim)
        temb = temb.reshape(B, L, dim)
        fr = self.rope(pos)
        for i in range(self.cfg['num_layers']):
            p = f'blocks.{i}.'
            sh, sc, gt, csh, csc, cg = (W[p + 'scale_shift_table'][None] + tproj).unbind(2)
            h = self.ln(x) * (1 + sc) + sh
            q = self.apply_rope(self.rms(self.lin(h, p + 'attn1.to_q'), W[p + 'attn1.norm_q.weight']).unflatten(2, (H, hd)), fr)
            k = self.apply_rope(self.rms(self.lin(h, p + 'attn1.to_k'), W[p + 'attn1.norm_k.weight']).unflatten(2, (H, hd)), fr)
            v = self.lin(h, p + 'attn1.to_v').unflatten(2, (H, hd))
            self.make_room(self.cache[i], L, i == 0)
            K = torch.cat([e[0] for e in self.cache[i]] + [k], 1)
            V = torch.cat([e[1] for e in self.cache[i]] + [v], 1)
            if write:
                self.cache[i].append([k, v, write, tag])
            x = x + self.lin(self.sdpa(q, K, V).flatten(2), p + 'attn1.to_out.0') * gt
            h = self.ln(x, W[p + 'norm2.weight'], W[p + 'norm2.bias'])
            q = self.rms(self.lin(h, p + 'attn2.to_q'), W[p + 'attn2.norm_q.weight']).unflatten(2, (H, hd))
            k2 = self.rms(self.lin(txt, p + 'attn2.to_k'), W[p + 'attn2.norm_k.weight']).unflatten(2, (H, hd))
            v2 = self.lin(txt, p + 'attn2.to_v').unflatten(2, (H, hd))
            x = x + self.lin(self.sdpa(q, k2, v2).flatten(2), p + 'attn2.to_out.0')
            h = self.ln(x) * (1 + csc) + csh
            x = x + self.lin(self.gelu(self.lin(h, p + 'ffn.net.0.proj')), p + 'ffn.net.2') * cg
        mod = W['scale_shift_table'][None] + temb[:, :, None]
        x = self.ln(x) * (1 + mod[:, :, 1]) + mod[:, :, 0]
        return self.lin(x, 'action_proj_out') if mode == 'action' else self.lin(x, 'proj_out')


class Episode:
    """The chunk procedure of one episode: imagine a chunk (video loop, then action loop),
    then write the real observation back (cache construction)."""

    def __init__(self, model, run, text, negative_text):
        self.m, self.r = model, run
        self.lh, self.lw, self.A, self.F = run['lat_h'], run['lat_w'], run['action_per_frame'], run.get('frame_chunk_size', 2)
        g, ga = run['guidance'], run.get('action_guidance', 1.0)
        self.B = 2 if (g > 1 or ga > 1) else 1
        self.text = torch.cat([text, negative_text], 0)[:self.B].float()
        self.used = run['used_action_channel_ids']
        self.mask = torch.zeros(30, dtype=torch.bool)
        self.mask[self.used] = True
        self.inv = [len(self.used)] * 30
        for i, j in enumerate(self.used):
            self.inv[j] = i
        self.q01 = torch.tensor(run['norm_q01']).view(-1, 1, 1)
        self.q99 = torch.tensor(run['norm_q99']).view(-1, 1, 1)
        self.fs = 0

    def vid_tokens(self, x):
        c, Fx, h, w = x.shape[1:]
        return x.reshape(1, c, Fx, h // 2, 2, w // 2, 2).permute(0, 2, 3, 5, 1, 4, 6).reshape(1, Fx * (h // 2) * (w // 2), c * 4).expand(self.B, -1, -1)

    def vid_untok(self, y, Fx):
        lh, lw = self.lh, self.lw
        return y.reshape(y.shape[0], Fx, lh // 2, lw // 2, 1, 2, 2, 48).permute(0, 7, 1, 4, 2, 5, 3, 6).reshape(y.shape[0], 48, Fx, lh, lw)

    def vpos(self, Fx, fs):
        return torch.tensor([[fs + f, i, j] for f in range(Fx) for i in range(self.lh // 2) for j in range(self.lw // 2)], dtype=torch.float64)

    def apos(self, Fx, fs):
        A = self.A
        return torch.tensor([[fs + f + k / (A + 1), -1, -1] for f in range(Fx) for k in range(1, A + 1)], dtype=torch.float64)

    def act_tokens(self, x):
        return x.permute(0, 2, 3, 4, 1).reshape(1, x.shape[2] * self.A, 30).expand(self.B, -1, -1)

    @staticmethod
    def guide(y, G):
        return y[1:] + G * (y[:1] - y[1:]) if G > 1 else y[:1]

    def imagine(self, noise_video, noise_action, init_latent, tag=''):
        """One chunk's video then action loop; returns (latents, actions in robot units
        [16, F, A]). In chunk 0 latent frame 0 is pinned to `init_latent` at timestep 0 and
        action frame 0 to zeros."""
        r, m, F, A, fs = self.r, self.m, self.F, self.A, self.fs
        per = (self.lh // 2) * (self.lw // 2)
        lat = noise_video.float().clone()
        sig = schedule(r['video_steps'], r.get('video_shift', 5.0))
        ts = [s * 1000 for s in sig] + [0.0]
        for i, t in enumerate(ts):
            last = i == len(ts) - 1
            if fs == 0:
                lat[:, :, 0:1] = init_latent
            tt = torch.full((F,), t)
            if fs == 0:
                tt[0] = 0
            y = m.forward(self.vid_tokens(lat), tt.repeat_interleave(per)[None].expand(self.B, -1), self.vpos(F, fs),
                          self.text, 'video', PRED if last else 0, f'pred video {tag}')
            if not last:
                lat = lat + self.guide(self.vid_untok(y, F), r['guidance']) * ((sig[i + 1] if i + 1 < len(sig) else 0.0) - sig[i])
            if fs == 0:
                lat[:, :, 0:1] = init_latent
        act = noise_action.float().clone()
        sig = schedule(r['action_steps'], r.get('action_shift', 1.0))
        ts = [s * 1000 for s in sig] + [0.0]
        for i, t in enumerate(ts):
            last = i == len(ts) - 1
            if fs == 0:
                act[:, :, 0:1] = 0
            act[:, ~self.mask] = 0
            tt = torch.full((F,), t)
            if fs == 0:
                tt[0] = 0
            y = m.forward(self.act_tokens(act), tt.repeat_interleave(A)[None].expand(self.B, -1), self.apos(F, fs),
                          self.text, 'action', PRED if last else 0, f'pred action {tag}')
            if not last:
                act = act + self.guide(y.reshape(self.B, F, A, 30).permute(0, 3, 1, 2)[..., None], r.get('action_guidance', 1.0)) * (
                    (sig[i + 1] if i + 1 < len(sig) else 0.0) - sig[i])
            if fs == 0:
                act[:, :, 0:1] = 0
        act[:, ~self.mask] = 0
        actions = ((act[0, ..., 0] + 1) / 2 * (self.q99 - self.q01 + 1e-6) + self.q01)[self.used]
        return lat, actions

    def observe(self, real_latents, executed_actions, tag=''):
        """Cache construction: drop predicted entries, write the real latents and the executed
        actions (robot units [16, frames, A]) at timestep 0; advance the frame counter."""
        m, A = self.m, self.A
        m.drop_predicted()
        ex = executed_actions.float()
        pad = torch.cat([ex, torch.zeros((1,) + tuple(ex.shape[1:]))], 0)[self.inv]
        an = ((pad - self.q01) / (self.q99 - self.q01 + 1e-6) * 2 - 1)[None, ..., None].clone()
        an[:, ~self.mask] = 0
        Fr = real_latents.shape[2]
        per = (self.lh // 2) * (self.lw // 2)
        m.forward(self.vid_tokens(real_latents.float()), torch.zeros(self.B, Fr * per), self.vpos(Fr, self.fs), self.text, 'video', REAL,
                  f'real video {tag}')
        m.forward(self.act_tokens(an), torch.zeros(self.B, an.shape[2] * A), self.apos(an.shape[2], self.fs), self.text, 'action', REAL,
                  f'real action {tag}')
        self.fs += Fr


def run_episode(cfg, W, run, C, chunks):
    """Runs `chunks` closed-loop chunks on the inputs C (fixture names); returns the outputs
    (chunkK.frame_st_id, pred_latents, pred_actions) and the eviction events."""
    model = Transformer(cfg, W, run['cache_capacity_tokens'])
    ep = Episode(model, run, C['text_emb'], C['negative_text_emb'])
    init = C['chunk0.init_latent'].float()
    out = {}
    for c in range(chunks):
        pre = f'chunk{c}.'
        out[pre + 'frame_st_id'] = torch.tensor([float(ep.fs)])
        lat, actions = ep.imagine(C[pre + 'noise_video'], C[pre + 'noise_action'], init, str(c))
        out[pre + 'pred_latents'] = lat.clone()
        out[pre + 'pred_actions'] = actions.clone()
        real = C[pre + 'real_latents'].float()
        if ep.fs == 0:
            real = torch.cat([init, real], 2)
        ep.observe(real, C[pre + 'executed_actions'], str(c))
    return out, model.events


def bf16_weights(W):
    """Every linear layer's weight (the 2-d tensors) in bf16, the rest as it is: the released
    checkpoint's format, and what fare's `model.dtype = "bf16"` converts."""
    return {k: v.to(torch.bfloat16) if v.dim() == 2 else v for k, v in W.items()}


def fixture_outputs(fixture, weights=None, bf16=False):
    """Our outputs for every reference output of a fixture (weights from `weights`, by default
    the fixture itself), and the fixture's tensors."""
    cfg, W = load_weights(weights or fixture)
    if bf16:
        W = bf16_weights(W)
    C = load_file(os.path.join(fixture, 'cases.safetensors'))
    run = json.load(open(os.path.join(fixture, 'case_config.json')))
    with torch.autocast('cpu', dtype=torch.bfloat16, enabled=bf16):
        ours = _fixture_outputs(cfg, W, C, run)
    return {k: v.float() for k, v in ours.items()}, C


def _fixture_outputs(cfg, W, C, run):
    ours = {}
    if 'fwd.video_in' in C:
        m = Transformer(cfg, W, run['cache_capacity_tokens'])
        ep = Episode(m, run, C['text_emb'], C['negative_text_emb'])
        vin = C['fwd.video_in']
        per = vin.shape[2] * (vin.shape[3] // 2) * (vin.shape[4] // 2)
        y = m.forward(ep.vid_tokens(vin), torch.full((ep.B, per), float(C['fwd.video_t'].item())), ep.vpos(vin.shape[2], 0), ep.text,
                      'video')
        ours['fwd.video_out'] = y.reshape(ep.B, -1, 48)  # b l (n c) -> b (l n) c
        ain = C['fwd.action_in'].clone()
        ain[:, ~ep.mask] = 0
        ours['fwd.action_out'] = m.forward(ep.act_tokens(ain), torch.full((ep.B, ain.shape[2] * ep.A), float(C['fwd.action_t'].item())),
                                           ep.apos(ain.shape[2], 0), ep.text, 'action')
    chunks = run.get('chunks', 3)
    out, _ = run_episode(cfg, W, run, C, chunks)
    ours.update({k: v for k, v in out.items() if not k.endswith('frame_st_id')})
    return ours


def max_rel(v, ref):
    """max |v - ref| / max |ref|, the measure of fare's parity report."""
    ref = ref.double()
    return ((v.double() - ref).abs().max() / ref.abs().max().clamp_min(1e-30)).item()


def cmd_check(a):
    torch.set_grad_enabled(False)
    ours, C = fixture_outputs(a.fixture, a.weights)
    worst = 0.0
    for name, v in ours.items():
        rel = max_rel(v, C[name].float())
        worst = max(worst, rel)
        print(f'{name:<24} max_rel {rel:.3e}')
    print(f'worst {worst:.3e}: ' + ('parity passed' if worst <= 1e-4 else 'PARITY FAILED'))
    return 0 if worst <= 1e-4 else 1


def cmd_yardstick(a):
    torch.set_grad_enabled(False)
    ours, C = fixture_outputs(a.fixture, a.weights, bf16=True)
    tensors = {}
    for name, v in ours.items():
        tensors[name] = max_rel(v, C[name].float())
        print(f'{name:<24} bf16 max_rel {tensors[name]:.3e}')
    doc = {
        'what': "per output tensor, max|ours - ref| / max|ref| of PyTorch's bf16 run (bf16 weights for "
                'every 2-d tensor, torch.autocast("cpu", bfloat16)) against the fixture\'s f32 reference; '
                'written by scripts/lingbot_torch.py yardstick',
        'torch': torch.__version__,
        'tensors': tensors,
    }
    path = os.path.join(a.fixture, 'bf16_yardstick.json')
    with open(path, 'w') as f:
        json.dump(doc, f, indent=1)
        f.write('\n')
    print(f'wrote {path}')
    return 0


def cmd_time(a):
    torch.set_grad_enabled(False)
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    cfg, W = load_weights(a.ckpt)
    if a.bf16:
        W = {k: v.to(torch.bfloat16) if v.dim() == 2 else v for k, v in W.items()}
    W = {k: v.to(dev) for k, v in W.items()}
    # Factory calls inside the procedure (positions, masks, schedules) follow the device; the
    # random inputs are drawn on the CPU from one seeded generator and moved, so a GPU run
    # sees the CPU run's inputs.
    torch.set_default_device(dev)
    g = torch.Generator(device='cpu').manual_seed(0)
    rn = lambda *shape: torch.randn(*shape, generator=g, device='cpu').to(dev)
    sync = torch.cuda.synchronize if dev.type == 'cuda' else (lambda: None)
    lat_tok = 2 * a.lat_h * a.lat_w // 4
    act_tok = 2 * a.action_per_frame
    run = dict(lat_h=a.lat_h, lat_w=a.lat_w, action_per_frame=a.action_per_frame, video_steps=a.video_steps,
               action_steps=a.action_steps, guidance=a.guidance, video_shift=5.0, action_shift=1.0,
               cache_capacity_tokens=(a.attn_window // 2) * (lat_tok + act_tok), used_action_channel_ids=ROBOTWIN_USED,
               norm_q01=ROBOTWIN_Q01, norm_q99=ROBOTWIN_Q99)
    td = cfg['text_dim']
    C = {'text_emb': rn(1, a.text_len, td), 'negative_text_emb': rn(1, a.text_len, td)}
    init = rn(1, 48, 1, a.lat_h, a.lat_w)
    model = Transformer(cfg, W, run['cache_capacity_tokens'])
    ep = Episode(model, run, C['text_emb'], C['negative_text_emb'])
    ctx = torch.autocast(dev.type, dtype=torch.bfloat16) if a.bf16 else torch.autocast(dev.type, enabled=False)
    times = []
    with ctx:
        for c in range(a.chunks):
            nv = rn(1, 48, 2, a.lat_h, a.lat_w)
            na = rn(1, 30, 2, a.action_per_frame, 1)
            real = rn(1, 48, 1 if c == 0 else 2, a.lat_h, a.lat_w)
            executed = 0.1 * rn(16, 2, a.action_per_frame)
            sync()
            t0 = time.perf_counter()
            ep.imagine(nv, na, init, str(c))
            if ep.fs == 0:
                real = torch.cat([init, real], 2)
            ep.observe(real, executed, str(c))
            sync()
            times.append((time.perf_counter() - t0) * 1000)
            print(f'chunk {c}: {times[-1]:.1f} ms', flush=True)
    print(json.dumps({'chunk_ms': times, 'mean_ms': sum(times) / len(times), 'threads': a.threads, 'bf16': a.bf16,
                      'device': str(dev)}))
    return 0


def cmd_matmul(a):
    torch.set_grad_enabled(False)
    torch.set_num_threads(a.threads)
    shapes = [tuple(int(x) for x in s.split('x')) for s in a.shapes]
    rows = []
    for (m, k, n) in shapes:
        for dt in (torch.float32, torch.bfloat16):
            x, w = torch.randn(m, k).to(dt), torch.randn(k, n).to(dt)
            # One warm-up, then up to --reps timed runs, fewer once 3 s are spent (a CPU without
            # bf16 units takes about a minute per 2048^3 bf16 product).
            x @ w
            best, spent, reps = float('inf'), 0.0, 0
            while reps < a.reps and (reps == 0 or spent < 3.0):
                t0 = time.perf_counter()
                x @ w
                dt_s = time.perf_counter() - t0
                best, spent, reps = min(best, dt_s), spent + dt_s, reps + 1
            rows.append({'shape': f'{m}x{k}x{n}', 'dtype': str(dt).split('.')[-1], 'best_ms': best * 1e3, 'reps': reps,
                         'gflops': 2 * m * k * n / best / 1e9})
            print(f"{rows[-1]['shape']:>16} {rows[-1]['dtype']:>9} {rows[-1]['gflops']:8.1f} GFLOP/s", flush=True)
    print(json.dumps({'threads': a.threads, 'torch': torch.__version__, 'rows': rows}))
    return 0


def cmd_make_fixture(a):
    torch.set_grad_enabled(False)
    cfg, W = load_weights(a.weights)
    base = json.load(open(os.path.join(a.weights, 'case_config.json')))
    A, lh, lw, F = a.action_per_frame, a.lat_h, a.lat_w, 2
    lat_tok = F * lh * lw // 4
    act_tok = F * A
    cap = (a.attn_window // 2) * (lat_tok + act_tok)
    g = torch.Generator().manual_seed(a.seed)
    td = cfg['text_dim']
    tl = 8
    C = {'text_emb': torch.randn(1, tl, td, generator=g), 'negative_text_emb': torch.randn(1, tl, td, generator=g),
         'chunk0.init_latent': torch.randn(1, 48, 1, lh, lw, generator=g)}
    for c in range(a.chunks):
        C[f'chunk{c}.noise_video'] = torch.randn(1, 48, F, lh, lw, generator=g)
        C[f'chunk{c}.noise_action'] = torch.randn(1, 30, F, A, 1, generator=g)
        C[f'chunk{c}.real_latents'] = torch.randn(1, 48, a.first_real_frames if c == 0 else F, lh, lw, generator=g)
        C[f'chunk{c}.executed_actions'] = 0.1 * torch.randn(16, 1 + a.first_real_frames if c == 0 else F, A, generator=g)
    use_cfg = a.guidance > 1 or a.action_guidance > 1
    run = dict(base, lat_h=lh, lat_w=lw, action_per_frame=A, video_steps=a.video_steps, action_steps=a.action_steps,
               guidance=a.guidance, action_guidance=a.action_guidance, attn_window=a.attn_window, chunks=a.chunks, seed=a.seed,
               latent_tokens_per_chunk=lat_tok, action_tokens_per_chunk=act_tok, cache_capacity_tokens=cap, use_cfg=use_cfg,
               text_len=tl, first_real_frames=a.first_real_frames)
    out, events = run_episode(cfg, W, run, C, a.chunks)
    C.update(out)
    os.makedirs(a.out, exist_ok=True)
    save_file({k: v.contiguous().float() for k, v in C.items()}, os.path.join(a.out, 'cases.safetensors'))
    json.dump(dict(run, eviction_events=events), open(os.path.join(a.out, 'case_config.json'), 'w'), indent=1)
    print(f'capacity {cap} tokens; {len(events)} eviction events, {sum(e.startswith("trim") for e in events)} partial:')
    print('\n'.join(events))
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    c = sub.add_parser('check', help='run a parity fixture and compare with its reference outputs')
    c.add_argument('--fixture', required=True)
    c.add_argument('--weights', help="a folder whose transformer/ to use (default: the fixture's)")
    t = sub.add_parser('time', help='time the chunk procedure on a checkpoint folder')
    t.add_argument('--ckpt', required=True)
    t.add_argument('--threads', type=int, default=2)
    t.add_argument('--chunks', type=int, default=4)
    t.add_argument('--lat-h', type=int, default=24)
    t.add_argument('--lat-w', type=int, default=20)
    t.add_argument('--action-per-frame', type=int, default=16)
    t.add_argument('--video-steps', type=int, default=25)
    t.add_argument('--action-steps', type=int, default=50)
    t.add_argument('--guidance', type=float, default=5.0)
    t.add_argument('--text-len', type=int, default=64)
    t.add_argument('--attn-window', type=int, default=72)
    t.add_argument('--bf16', action='store_true', help='bf16 weights and autocast (the reference runs bf16)')
    t.add_argument('--device', default='cpu', help='cpu or cuda (scripts/gpu-check.sh)')
    y = sub.add_parser('yardstick', help="record PyTorch's bf16 error on a fixture (bf16_yardstick.json)")
    y.add_argument('--fixture', required=True)
    y.add_argument('--weights', help="a folder whose transformer/ to use (default: the fixture's)")
    mm = sub.add_parser('matmul', help="PyTorch's matmul speed in f32 and bf16 (GFLOP/s, best of up to --reps)")
    mm.add_argument('--threads', type=int, default=2)
    mm.add_argument('--reps', type=int, default=5)
    mm.add_argument('--shapes', nargs='+', default=['480x256x1024', '2048x2048x2048'], help='MxKxN')
    m = sub.add_parser('make-fixture', help='write a fixture for another run configuration')
    m.add_argument('--weights', required=True, help='a fixture folder whose transformer/ and case_config.json are reused')
    m.add_argument('--out', required=True)
    m.add_argument('--lat-h', type=int, default=6)
    m.add_argument('--lat-w', type=int, default=4)
    m.add_argument('--action-per-frame', type=int, default=4)
    m.add_argument('--video-steps', type=int, default=3)
    m.add_argument('--action-steps', type=int, default=4)
    m.add_argument('--guidance', type=float, default=5.0)
    m.add_argument('--action-guidance', type=float, default=2.0)
    m.add_argument('--attn-window', type=int, default=3)
    m.add_argument('--chunks', type=int, default=5)
    m.add_argument('--seed', type=int, default=1)
    m.add_argument('--first-real-frames', type=int, default=2,
                   help='latent frames observed during chunk 0 (the reference: 1); 2 misaligns the cache so evictions cut entries')
    a = ap.parse_args()
    return {'check': cmd_check, 'time': cmd_time, 'make-fixture': cmd_make_fixture, 'yardstick': cmd_yardstick,
            'matmul': cmd_matmul}[a.cmd](a)


if __name__ == '__main__':
    raise SystemExit(main())
