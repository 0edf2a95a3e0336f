"""LingBot-VA's shared-backbone transformer (`WanTransformer3DModel`) in PyTorch, with the
reference tensor names, and the chunk procedure fare-wam runs (crates/fare-wam/src/sampler.rs):
the project's one PyTorch implementation of the model. The trainer (`train.py`) trains it; the
comparisons with fare (`scripts/lingbot_torch.py`: parity, PyTorch's bf16 error, speed, extra
fixtures) run it.

Two ways to run the same function:
- `ChunkSampler`: the inference chunk procedure over an explicit KV cache (video loop, predicted
  write, action loop, cache construction), as docs/design/spec.md §2 and the parity fixture
  describe it. By default it skips what fare skips (write-only passes stop after the last
  layer's K/V; the action loop's final predicted write only evicts), with identical outputs;
  `reference_work=True` runs every pass of the reference procedure in full (what `time`
  measures).
- `LingBot.forward_sequence`: one pass over many token groups with a block mask, used for
  training: a clean copy and a noisy copy of every chunk, where each group attends exactly to
  what the cache holds when fare runs the corresponding pass (see `sequence_mask`).

Conventions (docs/design/spec.md §2): keys are cached after QK-RMSNorm and RoPE (RoPE in
float64 with `double_rope=True`, as the reference), a pass attends to every valid cache entry
plus its own tokens with no mask, partial eviction of an entry drops its earliest tokens, and
"predicted" entries are dropped before cache construction from the real observation.

`python training/lingbot_torch.py check-fixture DIR` reproduces a lingbot-va-tiny-format parity
fixture; `check-equivalence` proves the masked training pass equals the cached chunk procedure;
`patch1-fixture OUT` writes the patch-1x1x1 parity fixture.

Layout on disk: `transformer/config.json` (diffusers style, the keys fare-wam's `WanConfig`
reads) and `transformer/diffusion_pytorch_model.safetensors` (any `*.safetensors` there is
read)."""
import argparse
import glob
import json
import math
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as Fn

WEIGHTS_FILE = 'diffusion_pytorch_model.safetensors'
CLASS_NAME = 'WanTransformer3DModel'
NUM_TRAIN_TIMESTEPS = 1000.0
# RoboTwin's 16 used channels of the 30 canonical ones: left xyz+quat, left gripper, right ...
ROBOTWIN_USED = [0, 1, 2, 3, 4, 5, 6, 28, 7, 8, 9, 10, 11, 12, 13, 29]
# ... and their quantile statistics over the 30 canonical channels (the `small` preset's defaults).
ROBOTWIN_Q01 = [-0.0617, -3.7e-05, -0.0878, -1, -1, -1, -1, -0.3547, -1.3e-06, -0.1198, -1, -1, -1, -1] + [0.0] * 16
ROBOTWIN_Q99 = [0.3463, 0.3997, 0.1475, 1, 1, 1, 1, 0.0342, 0.3914, 0.1792, 1, 1, 1, 1] + [0.0] * 14 + [1.0, 1.0]
NORM_EPS = 1e-6  # of the quantile normalisation


def wan_config(heads, head_dim, layers, ffn, text_dim, freq_dim, in_channels=48, action_dim=30, patch=(2, 2)):
    """A diffusers-style config dict with every key fare-wam's WanConfig reads; `patch` is the
    spatial patch (h, w) of a video token (the frame patch is always 1)."""
    d = head_dim
    if (d // 3) % 2 or (d - 2 * (d // 3)) % 2:
        raise ValueError(f'attention_head_dim {d}: the 3D RoPE split needs d/3 and d-2(d/3) even')
    return {'_class_name': CLASS_NAME, 'patch_size': [1, int(patch[0]), int(patch[1])], 'num_attention_heads': heads,
            'attention_head_dim': head_dim, 'in_channels': in_channels, 'out_channels': in_channels,
            'action_dim': action_dim, 'text_dim': text_dim, 'freq_dim': freq_dim, 'ffn_dim': ffn,
            'num_layers': layers, 'cross_attn_norm': True, 'eps': 1e-6, 'rope_max_seq_len': 1024,
            'pos_embed_seq_len': None, 'attn_mode': 'torch'}


# ----------------------------------------------------------------------------------------------
# Modules (names follow the reference checkpoint)
class RMSNorm(nn.Module):
    def __init__(self, dim, eps):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x):
        return Fn.rms_norm(x.float(), (x.shape[-1],), self.weight.float(), self.eps)


class Attention(nn.Module):
    def __init__(self, dim, kv_dim, eps):
        super().__init__()
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(kv_dim, dim)
        self.to_v = nn.Linear(kv_dim, dim)
        self.to_out = nn.ModuleList([nn.Linear(dim, dim)])
        self.norm_q = RMSNorm(dim, eps)
        self.norm_k = RMSNorm(dim, eps)


class GeluProj(nn.Module):
    def __init__(self, i, o):
        super().__init__()
        self.proj = nn.Linear(i, o)

    def forward(self, x):
        return Fn.gelu(self.proj(x), approximate='tanh')


class FeedForward(nn.Module):
    def __init__(self, dim, ffn):
        super().__init__()
        self.net = nn.ModuleList([GeluProj(dim, ffn), nn.Identity(), nn.Linear(ffn, dim)])

    def forward(self, x):
        return self.net[2](self.net[0](x))


class Block(nn.Module):
    def __init__(self, dim, ffn, eps):
        super().__init__()
        self.scale_shift_table = nn.Parameter(torch.randn(1, 6, dim) / dim ** 0.5)
        self.attn1 = Attention(dim, dim, eps)
        self.attn2 = Attention(dim, dim, eps)
        self.norm2 = nn.LayerNorm(dim, eps=eps, elementwise_affine=True)
        self.ffn = FeedForward(dim, ffn)


class MLP2(nn.Module):
    def __init__(self, i, o, act):
        super().__init__()
        self.linear_1 = nn.Linear(i, o)
        self.linear_2 = nn.Linear(o, o)
        self.act = act

    def forward(self, x):
        return self.linear_2(self.act(self.linear_1(x)))


class ConditionEmbedder(nn.Module):
    def __init__(self, dim, freq_dim, text_dim):
        super().__init__()
        self.time_embedder = MLP2(freq_dim, dim, Fn.silu)
        self.time_proj = nn.Linear(dim, 6 * dim)
        self.text_embedder = MLP2(text_dim, dim, lambda x: Fn.gelu(x, approximate='tanh'))


def timestep_sinusoid(t, n):
    """[..] timesteps -> [.., n]: flip_sin_to_cos (cos first), downscale_freq_shift 0."""
    half = n // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    e = t.float()[..., None] * freqs
    return torch.cat([torch.cos(e), torch.sin(e)], -1)


def rope_freqs(pos, head_dim, double):
    """pos [L,3] float64 (f, h, w) -> complex [L, head_dim/2] (f64 angles, as the reference)."""
    f = head_dim - 2 * (head_dim // 3)
    base = lambda d: 1.0 / (10000 ** (torch.arange(0, d, 2, dtype=torch.float64)[:d // 2] / d))
    ang = torch.cat([pos[:, 0:1] * base(f), pos[:, 1:2] * base(head_dim // 3),
                     pos[:, 2:3] * base(head_dim // 3)], -1)
    fr = torch.polar(torch.ones_like(ang), ang)
    return fr if double else fr.to(torch.complex64)


def apply_rope(x, fr):
    """x [B, L, H, d]; fr [L, d/2] (complex) -> rotated x in f32 (pairs rotated as complex)."""
    dt = torch.float64 if fr.dtype == torch.complex128 else torch.float32
    xc = torch.view_as_complex(x.to(dt).reshape(*x.shape[:-1], -1, 2).contiguous())
    return torch.view_as_real(xc * fr[None, :, None]).flatten(3).float()


def video_positions(frames, gh, gw, fs):
    return torch.tensor([[fs + f, i, j] for f in range(frames) for i in range(gh) for j in range(gw)],
                        dtype=torch.float64)


def action_positions(frames, per_frame, fs):
    return torch.tensor([[fs + f + k / (per_frame + 1), -1, -1] for f in range(frames)
                         for k in range(1, per_frame + 1)], dtype=torch.float64)


def patchify(x, p=(2, 2)):
    """[B, C, F, h, w] latents -> [B, F*(h/ph)*(w/pw), C*ph*pw] tokens
    (b c (f 1)(h ph)(w pw) -> b (f h w)(c 1 ph pw)); p = (ph, pw), the config's patch_size[1:]."""
    b, c, f, h, w = x.shape
    ph, pw = p
    return x.reshape(b, c, f, h // ph, ph, w // pw, pw).permute(0, 2, 3, 5, 1, 4, 6).reshape(
        b, f * (h // ph) * (w // pw), c * ph * pw)


def unpatchify(y, frames, h, w, c, p=(2, 2)):
    """[B, F*(h/ph)*(w/pw), c*ph*pw] (proj_out's `b l (n c)` order) -> [B, c, F, h, w]."""
    b = y.shape[0]
    ph, pw = p
    return y.reshape(b, frames, h // ph, w // pw, 1, ph, pw, c).permute(0, 7, 1, 4, 2, 5, 3, 6).reshape(
        b, c, frames, h, w)


def action_tokens(a):
    """[B, 30, F, A, 1] -> [B, F*A, 30]."""
    return a.permute(0, 2, 3, 4, 1).reshape(a.shape[0], a.shape[2] * a.shape[3], a.shape[1])


def action_untokens(y, frames):
    """[B, F*A, 30] -> [B, 30, F, A, 1]."""
    b, l, c = y.shape
    return y.reshape(b, frames, l // frames, c).permute(0, 3, 1, 2)[..., None]


class LingBot(nn.Module):
    """WanTransformer3DModel of LingBot-VA (shared backbone for video and action tokens)."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = dict(cfg)
        H, hd = cfg['num_attention_heads'], cfg['attention_head_dim']
        dim, eps = H * hd, cfg['eps']
        self.H, self.hd, self.dim, self.eps = H, hd, dim, eps
        self.C = cfg['in_channels']
        p = cfg['patch_size']
        if p[0] != 1:
            raise ValueError(f'patch_size {p}: the frame patch must be 1')
        self.patch = (p[1], p[2])
        self.patch_embedding_mlp = nn.Linear(self.C * p[0] * p[1] * p[2], dim)
        self.action_embedder = nn.Linear(cfg['action_dim'], dim)
        self.condition_embedder = ConditionEmbedder(dim, cfg['freq_dim'], cfg['text_dim'])
        self.condition_embedder_action = ConditionEmbedder(dim, cfg['freq_dim'], cfg['text_dim'])
        self.blocks = nn.ModuleList([Block(dim, cfg['ffn_dim'], eps) for _ in range(cfg['num_layers'])])
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, dim) / dim ** 0.5)
        self.proj_out = nn.Linear(dim, cfg['out_channels'] * p[0] * p[1] * p[2])
        self.action_proj_out = nn.Linear(dim, cfg['action_dim'])

    # -- io ------------------------------------------------------------------------------------
    @classmethod
    def load(cls, tdir):
        """A `transformer/` folder: config.json and every *.safetensors in it (a sharded
        checkpoint too), in float32."""
        from safetensors.torch import load_file
        cfg = json.load(open(os.path.join(tdir, 'config.json')))
        m = cls(cfg)
        files = sorted(glob.glob(os.path.join(tdir, '*.safetensors')))
        if not files:
            raise ValueError(f'{tdir}: no *.safetensors')
        sd = {}
        for f in files:
            sd.update({k: v.float() for k, v in load_file(f).items()})
        missing, unexpected = m.load_state_dict(sd, strict=False)
        if missing:
            raise ValueError(f'{tdir}: missing tensors {missing}')
        unexpected = [k for k in unexpected if not k.startswith('condition_embedder_action.text_embedder.')]
        if unexpected:
            raise ValueError(f'{tdir}: unexpected tensors {unexpected}')
        return m

    def save(self, tdir):
        from safetensors.torch import save_file
        os.makedirs(tdir, exist_ok=True)
        sd = {k: v.detach().float().contiguous() for k, v in self.state_dict().items()}
        # The reference's action condition embedder is a deep copy of the video one, text
        # embedder included (unused): write the copy so reference loaders find every tensor.
        for k in list(sd):
            if k.startswith('condition_embedder.text_embedder.'):
                sd['condition_embedder_action.' + k[len('condition_embedder.'):]] = sd[k].clone()
        save_file(sd, os.path.join(tdir, WEIGHTS_FILE))
        json.dump(self.cfg, open(os.path.join(tdir, 'config.json'), 'w'), indent=2)

    def bf16_linear_weights(self):
        """Every linear layer's weight (the 2-d tensors) in bf16, the rest as it is: the released
        checkpoint's format, and what fare's `model.dtype = "bf16"` converts. Run it under
        `torch.autocast(..., dtype=torch.bfloat16)`."""
        for p in self.parameters():
            if p.dim() == 2:
                p.data = p.data.to(torch.bfloat16)
        return self

    # -- pieces ----------------------------------------------------------------------------------
    def embed(self, mode, tokens, t_tok):
        """tokens [B, L, feat], t_tok [B, L] -> x, temb [B,L,dim], tproj [B,L,6,dim] (f32)."""
        ce = self.condition_embedder_action if mode == 'action' else self.condition_embedder
        emb = self.action_embedder if mode == 'action' else self.patch_embedding_mlp
        x = emb(tokens).float()
        temb = ce.time_embedder(timestep_sinusoid(t_tok, self.cfg['freq_dim'])).float()
        tproj = ce.time_proj(Fn.silu(temb)).float().unflatten(-1, (6, self.dim))
        return x, temb, tproj

    def text(self, text_emb):
        return self.condition_embedder.text_embedder(text_emb)

    def head(self, mode, x, temb):
        mod = self.scale_shift_table[None].float() + temb[:, :, None]
        x = Fn.layer_norm(x, (self.dim,), eps=self.eps) * (1 + mod[:, :, 1]) + mod[:, :, 0]
        return (self.action_proj_out if mode == 'action' else self.proj_out)(x).float()

    def blocks_forward(self, x, tproj, txt, fr, prefix=None, mask=None, on_kv=None, kv_only=False):
        """The blocks. prefix(i) -> (K, V) cached before this pass's keys (or None);
        on_kv(i, k, v) sees this pass's keys (after RoPE) and values per layer."""
        B, L, _ = x.shape
        H, hd = self.H, self.hd
        for i, blk in enumerate(self.blocks):
            sh, sc, gt, csh, csc, cg = (blk.scale_shift_table[None].float() + tproj).unbind(2)
            h = Fn.layer_norm(x, (self.dim,), eps=self.eps) * (1 + sc) + sh
            a = blk.attn1
            q = apply_rope(a.norm_q(a.to_q(h)).unflatten(2, (H, hd)), fr)
            k = apply_rope(a.norm_k(a.to_k(h)).unflatten(2, (H, hd)), fr)
            v = a.to_v(h).unflatten(2, (H, hd))
            if on_kv is not None:
                on_kv(i, k, v)
            pk = prefix(i) if prefix is not None else None
            if kv_only and i == len(self.blocks) - 1:
                return None
            K, V = k, v
            if pk is not None:
                K, V = torch.cat([pk[0], k], 1), torch.cat([pk[1], v.to(pk[1].dtype)], 1)
            dt = q.dtype if not torch.is_autocast_enabled('cpu') else torch.bfloat16
            o = Fn.scaled_dot_product_attention(q.transpose(1, 2).to(dt), K.transpose(1, 2).to(dt),
                                                V.transpose(1, 2).to(dt), attn_mask=mask).transpose(1, 2)
            x = x + a.to_out[0](o.flatten(2)).float() * gt
            h = blk.norm2(x)
            c = blk.attn2
            q = c.norm_q(c.to_q(h)).unflatten(2, (H, hd))
            k2 = c.norm_k(c.to_k(txt)).unflatten(2, (H, hd))
            v2 = c.to_v(txt).unflatten(2, (H, hd))
            o = Fn.scaled_dot_product_attention(q.transpose(1, 2).to(dt), k2.transpose(1, 2).to(dt),
                                                v2.transpose(1, 2).to(dt)).transpose(1, 2)
            x = x + c.to_out[0](o.flatten(2)).float()
            h = Fn.layer_norm(x, (self.dim,), eps=self.eps) * (1 + csc) + csh
            x = x + blk.ffn(h).float() * cg
        return x

    def forward_sequence(self, groups, text_emb, mask, double_rope=False):
        """Training pass: groups = [(mode, tokens [B,L,feat], t_tok [B,L], pos [L,3])...] in sequence
        order, mask [Ltot, Ltot] bool (True = may attend). Returns the head output of every group."""
        xs, tembs, tprojs, poss = [], [], [], []
        for mode, tok, t, pos in groups:
            x, temb, tproj = self.embed(mode, tok, t)
            xs.append(x); tembs.append(temb); tprojs.append(tproj); poss.append(pos)
        x, temb, tproj = torch.cat(xs, 1), torch.cat(tembs, 1), torch.cat(tprojs, 1)
        fr = rope_freqs(torch.cat(poss, 0), self.hd, double_rope).to(x.device)
        x = self.blocks_forward(x, tproj, self.text(text_emb), fr, mask=mask)
        outs, o = [], 0
        for (mode, tok, _, _), tm in zip(groups, tembs):
            L = tok.shape[1]
            outs.append(self.head(mode, x[:, o:o + L], tm))
            o += L
        return outs


# ----------------------------------------------------------------------------------------------
# The chunk procedure over an explicit KV cache (fare-wam's sampler; the fixture's procedure)
def flow_sigmas(steps, shift):
    s = torch.linspace(1, 0, steps + 1, dtype=torch.float64)[:-1]
    return (shift * s / (1 + (shift - 1) * s)).tolist()


class ActionCodec:
    """Quantile normalisation of the used channels into the 30 canonical ones (fare-wam's actions.rs)."""

    def __init__(self, used, q01, q99, action_dim=30):
        self.used = list(used)
        self.q01 = torch.tensor(q01, dtype=torch.float32).view(-1, 1, 1)
        self.q99 = torch.tensor(q99, dtype=torch.float32).view(-1, 1, 1)
        self.mask = torch.zeros(action_dim, dtype=torch.bool)
        self.mask[self.used] = True
        self.inv = [len(self.used)] * action_dim
        for i, j in enumerate(self.used):
            self.inv[j] = i

    def normalize(self, ex):
        """ex [16, F, A] robot units -> [1, 30, F, A, 1] normalised, unused channels 0."""
        pad = torch.cat([ex, torch.zeros((1,) + tuple(ex.shape[1:]))], 0)[self.inv]
        an = ((pad - self.q01) / (self.q99 - self.q01 + NORM_EPS) * 2 - 1)[None, ..., None].clone()
        an[:, ~self.mask] = 0
        return an

    def denormalize(self, act):
        """[1, 30, F, A, 1] -> [16, F, A] robot units."""
        return ((act[0, ..., 0] + 1) / 2 * (self.q99 - self.q01 + NORM_EPS) + self.q01)[self.used]


class KvCache:
    """Per layer a list of entries [k, v, kind, tag] (kind 0 temporary, 1 predicted, 2 real) in a
    fixed pool of `capacity` tokens, oldest-first eviction (an entry's earliest tokens when only
    part of it must go), as the reference and fare-wam's cache do. A tag is `<what> <chunk>`
    (e.g. `real video 3`); `events` lists the evictions, as seen by layer 0."""

    def __init__(self, layers, capacity):
        self.layers = [[] for _ in range(layers)]
        self.capacity = capacity
        self.events = []

    def make_room(self, i, n):
        entries = self.layers[i]
        while self.capacity - sum(e[0].shape[1] for e in entries) < n:
            need = n - (self.capacity - sum(e[0].shape[1] for e in entries))
            e = entries[0]
            if e[0].shape[1] <= need:
                entries.pop(0)
                if i == 0: self.events.append(f'drop {e[3]}')
            else:
                e[0], e[1] = e[0][:, need:], e[1][:, need:]
                if i == 0: self.events.append(f'trim {need} of {e[3]}')

    def prefix(self, i):
        e = self.layers[i]
        if not e:
            return None
        return torch.cat([x[0] for x in e], 1), torch.cat([x[1] for x in e], 1)

    def drop_predicted(self):
        for l in self.layers:
            l[:] = [e for e in l if e[2] != 1]


class ChunkSampler:
    """One episode's chunk procedure (fare-wam's WorldActionModel::generate_chunk and
    construct_cache), over a `KvCache`. `run` holds the run configuration's keys (lat_h, lat_w,
    frame_chunk_size, action_per_frame, video/action steps, shifts and guidance, attn_window,
    used_action_channel_ids, norm_q01/q99; a `cache_capacity_tokens` there must agree with
    attn_window). `double_rope`: RoPE angles in float64, as the reference. `reference_work`:
    run the work the reference does and never uses as well (write passes to the output head,
    the action loop's final timestep-0 pass writing predicted actions); the outputs are the
    same either way."""

    def __init__(self, model, run, text_emb, negative_emb=None, double_rope=False, reference_work=False):
        self.m, self.run = model, run
        self.A = run['action_per_frame']; self.F = run['frame_chunk_size']
        self.lh, self.lw = run['lat_h'], run['lat_w']
        self.p = model.patch
        self.gh, self.gw = self.lh // self.p[0], self.lw // self.p[1]
        self.use_cfg = run['guidance'] > 1 or run['action_guidance'] > 1
        self.B = 2 if self.use_cfg else 1
        text = text_emb if not self.use_cfg else torch.cat([text_emb, negative_emb], 0)
        self.text = text.float()
        self.codec = ActionCodec(run['used_action_channel_ids'], run['norm_q01'], run['norm_q99'])
        self.double = double_rope
        self.reference_work = reference_work
        lat_tok = self.F * self.gh * self.gw; act_tok = self.F * self.A
        capacity = (run['attn_window'] // 2) * (lat_tok + act_tok)
        if run.get('cache_capacity_tokens', capacity) != capacity:
            raise ValueError(f"cache_capacity_tokens {run['cache_capacity_tokens']}: attn_window "
                             f"{run['attn_window']} gives {capacity}")
        self.cache = KvCache(len(model.blocks), capacity)
        self.fs = 0
        self.chunk = 0
        self.pending_first = None

    def _pass(self, mode, tokens, t_tok, pos, write, tag, need_output=True):
        B, L, _ = tokens.shape
        need_output = need_output or self.reference_work
        x, temb, tproj = self.m.embed(mode, tokens, t_tok)
        fr = rope_freqs(pos, self.m.hd, self.double)
        cache = self.cache

        def on_kv(i, k, v):
            cache.make_room(i, L)
            on_kv.cur[i] = (k, v)
        on_kv.cur = {}

        def prefix(i):
            p = cache.prefix(i)
            if write:
                k, v = on_kv.cur[i]
                cache.layers[i].append([k, v, write, tag])
            return p
        x = self.m.blocks_forward(x, tproj, self.m.text(self.text[:B]), fr, prefix=prefix, on_kv=on_kv,
                                  kv_only=not need_output)
        return None if x is None else self.m.head(mode, x, temb)

    def vid_tokens(self, lat, B):
        return patchify(lat, self.p).expand(B, -1, -1)

    def single_pass(self, mode, x, t):
        """One pass that writes nothing, every row, every token at timestep `t` (the fixture's
        `fwd.*` cases): video latents [1,C,F',lh,lw] -> [B, F'*gh*gw*ph*pw, C] (proj_out's
        `b l (n c)` read as `b (l n) c`); actions [1,30,F',A,1] (unused channels zeroed) ->
        [B, F'*A, 30]. Positions start at the current frame."""
        B = self.B
        if mode == 'video':
            F = x.shape[2]
            y = self._pass('video', self.vid_tokens(x.float(), B), torch.full((B, F * self.gh * self.gw), float(t)),
                           video_positions(F, self.gh, self.gw, self.fs), 0, '')
            return y.reshape(B, -1, self.m.C)
        a = x.float().clone(); a[:, ~self.codec.mask] = 0
        return self._pass('action', action_tokens(a).expand(B, -1, -1), torch.full((B, a.shape[2] * a.shape[3]), float(t)),
                          action_positions(a.shape[2], a.shape[3], self.fs), 0, '')

    def generate(self, noise_video, noise_action, first_frame=None):
        """Returns (pred_latents [1,C,F,lh,lw], actions normalised [1,30,F,A,1], robot actions [16,F,A])."""
        run, F, A, B = self.run, self.F, self.A, self.B
        fs, c = self.fs, self.chunk
        if fs == 0 and first_frame is None:
            raise ValueError('first_frame: chunk 0 needs the encoded first observation')
        pinned = first_frame
        # every pass runs the cache's rows ([cond, uncond] when any guidance is on), as the reference
        guide = lambda y, G: y[1:2] + G * (y[:1] - y[1:2]) if G > 1 else y[:1]
        rows_v = rows_a = B
        nv = self.gh * self.gw
        lat = noise_video.float().clone()
        sig = flow_sigmas(run['video_steps'], run['video_shift'])
        ts = [s * NUM_TRAIN_TIMESTEPS for s in sig] + [0.0]
        for i, t in enumerate(ts):
            last = i == len(ts) - 1
            if pinned is not None: lat[:, :, 0:1] = pinned
            tt = torch.full((F,), float(t), dtype=torch.float32)
            if pinned is not None: tt[0] = 0
            rows = rows_a if last else rows_v
            y = self._pass('video', self.vid_tokens(lat, rows), tt.repeat_interleave(nv)[None].expand(rows, -1),
                           video_positions(F, self.gh, self.gw, fs), 1 if last else 0, f'pred video {c}',
                           need_output=not last)
            if not last:
                v = unpatchify(guide(y, run['guidance']), F, self.lh, self.lw, self.m.C, self.p)
                lat = lat + v * ((sig[i + 1] if i + 1 < len(sig) else 0.0) - sig[i])
            if pinned is not None: lat[:, :, 0:1] = pinned
        mask = self.codec.mask
        act = noise_action.float().clone()
        sig = flow_sigmas(run['action_steps'], run['action_shift'])
        for i in range(len(sig)):
            if pinned is not None: act[:, :, 0:1] = 0
            act[:, ~mask] = 0
            tt = torch.full((F,), float(sig[i] * NUM_TRAIN_TIMESTEPS), dtype=torch.float32)
            if pinned is not None: tt[0] = 0
            y = self._pass('action', action_tokens(act).expand(rows_a, -1, -1),
                           tt.repeat_interleave(A)[None].expand(rows_a, -1), action_positions(F, A, fs), 0, '')
            act = act + action_untokens(guide(y, run['action_guidance']), F) * \
                ((sig[i + 1] if i + 1 < len(sig) else 0.0) - sig[i])
        if pinned is not None: act[:, :, 0:1] = 0
        act[:, ~mask] = 0
        # The reference's final timestep-0 action pass writes predicted actions that the next
        # cache construction drops unread: only its eviction matters.
        if self.reference_work:
            self._pass('action', action_tokens(act).expand(rows_a, -1, -1), torch.zeros(rows_a, F * A),
                       action_positions(F, A, fs), 1, f'pred action {c}')
        else:
            for li in range(len(self.cache.layers)):
                self.cache.make_room(li, F * A)
        self.pending_first = pinned
        return lat, act, self.codec.denormalize(act)

    def construct(self, real_latents, executed):
        """Cache construction: real_latents [1,C,F',lh,lw] (without the pinned frame), executed
        [16, F_total, A] robot units (pinned frame's steps included)."""
        self.cache.drop_predicted()
        lat = real_latents.float()
        if self.pending_first is not None:
            lat = torch.cat([self.pending_first, lat], 2)
        self.pending_first = None
        an = self.codec.normalize(executed.float())
        Fr = lat.shape[2]
        B, c = self.B, self.chunk
        self._pass('video', self.vid_tokens(lat, B), torch.zeros(B, Fr * self.gh * self.gw),
                   video_positions(Fr, self.gh, self.gw, self.fs), 2, f'real video {c}', need_output=False)
        self._pass('action', action_tokens(an).expand(B, -1, -1), torch.zeros(B, an.shape[2] * self.A),
                   action_positions(an.shape[2], self.A, self.fs), 2, f'real action {c}', need_output=False)
        self.fs += Fr
        self.chunk += 1


def run_episode(model, run, C, chunks, double_rope=True, reference_work=False):
    """One closed-loop episode of `chunks` chunks on the inputs C (the fixture's names:
    text_emb, negative_text_emb, chunk0.init_latent, chunkK.noise_video / noise_action /
    real_latents / executed_actions). Returns the outputs (chunkK.frame_st_id, pred_latents,
    pred_actions in robot units) and the cache's eviction events."""
    s = ChunkSampler(model, run, C['text_emb'], C['negative_text_emb'], double_rope=double_rope,
                     reference_work=reference_work)
    out = {}
    for c in range(chunks):
        p = f'chunk{c}.'
        out[p + 'frame_st_id'] = torch.tensor([float(s.fs)])
        lat, _, acts = s.generate(C[p + 'noise_video'], C[p + 'noise_action'],
                                  C['chunk0.init_latent'].float() if c == 0 else None)
        out[p + 'pred_latents'], out[p + 'pred_actions'] = lat.clone(), acts.clone()
        s.construct(C[p + 'real_latents'], C[p + 'executed_actions'])
    return out, s.cache.events


def model_outputs(model, run, C, double_rope=True, reference_work=False):
    """Every output a fixture records, from its inputs C: the `fwd.*` single passes (when the
    fixture has them) and its episode's pred_latents / pred_actions (run['chunks'] chunks)."""
    out = {}
    if 'fwd.video_in' in C:
        s = ChunkSampler(model, run, C['text_emb'], C['negative_text_emb'], double_rope=double_rope,
                         reference_work=reference_work)
        out['fwd.video_out'] = s.single_pass('video', C['fwd.video_in'], C['fwd.video_t'].item())
        out['fwd.action_out'] = s.single_pass('action', C['fwd.action_in'], C['fwd.action_t'].item())
    ep, _ = run_episode(model, run, C, run.get('chunks', 3), double_rope, reference_work)
    out.update({k: v for k, v in ep.items() if not k.endswith('frame_st_id')})
    return out, ep


def fixture_outputs(fixture_dir, weights_dir=None, bf16=False, reference_work=False):
    """(outputs, tensors, episode): the model's outputs for a fixture (`model_outputs`; weights
    from `weights_dir`/transformer, by default the fixture's own; f64 RoPE), the fixture's
    tensors (float32), and `run_episode`'s outputs (with the chunkK.frame_st_id it ran at).
    bf16: bf16 weights for every linear layer and `torch.autocast("cpu", bfloat16)`."""
    from safetensors.torch import load_file
    m = LingBot.load(os.path.join(weights_dir or fixture_dir, 'transformer')).eval()
    if bf16:
        m.bf16_linear_weights()
    run = json.load(open(os.path.join(fixture_dir, 'case_config.json')))
    C = {k: v.float() for k, v in load_file(os.path.join(fixture_dir, 'cases.safetensors')).items()}
    with torch.no_grad(), torch.autocast('cpu', dtype=torch.bfloat16, enabled=bf16):
        ours, ep = model_outputs(m, run, C, reference_work=reference_work)
    return {k: v.float() for k, v in ours.items()}, C, ep


def max_rel(v, ref):
    """max |v - ref| / max |ref| (in float64), the measure of fare's parity report."""
    ref = ref.double()
    return ((v.double() - ref).abs().max() / ref.abs().max().clamp_min(1e-30)).item()


# ----------------------------------------------------------------------------------------------
# Training sequence: clean + noisy copies of every chunk, with the mask of the chunk procedure
CV, CA, NV, NA = 0, 1, 2, 3  # clean video, clean action, noisy video, noisy action


def sequence_layout(n_chunks, video_tok, action_tok):
    """Token kinds and chunk indices of the training sequence: per chunk [CV, CA, NV, NA]."""
    kinds, chunks = [], []
    for c in range(n_chunks):
        for k, n in ((CV, video_tok), (CA, action_tok), (NV, video_tok), (NA, action_tok)):
            kinds += [k] * n; chunks += [c] * n
    return torch.tensor(kinds), torch.tensor(chunks)


def sequence_mask(n_chunks, video_tok, action_tok):
    """[L, L] bool. What fare's cache holds when each pass of chunk c runs:
    - CV (the real video write; also the predicted video write, teacher-forced): real chunks < c + itself;
    - CA (the real action write): real chunks < c + CV(c) (written just before) + itself;
    - NV (a video-loop step): real chunks < c + itself;
    - NA (an action-loop step): real chunks < c + the chunk's video (predicted write = CV(c)) + itself."""
    kinds, chunks = sequence_layout(n_chunks, video_tok, action_tok)
    qk, kk = kinds[:, None], kinds[None, :]
    qc, kc = chunks[:, None], chunks[None, :]
    clean_k = (kk == CV) | (kk == CA)
    earlier = (kc < qc) & clean_k
    same = kc == qc
    own = same & (qk == kk)
    sees_video = same & (kk == CV) & ((qk == CA) | (qk == NA))
    return earlier | own | sees_video


# ----------------------------------------------------------------------------------------------
# Checks
def check_fixture(fixture_dir, tol, weights_dir=None):
    """Runs the fixture's cases through LingBot + ChunkSampler (skipping what fare skips) and
    compares every tensor (weights from `weights_dir`/transformer, default the fixture's own)."""
    torch.set_grad_enabled(False)
    ours, C, ep = fixture_outputs(fixture_dir, weights_dir)
    for k, v in ep.items():
        if k.endswith('frame_st_id') and k in C:
            assert int(v.item()) == int(C[k].item()), (k, v, C[k])
    worst = 0.0
    for name, v in ours.items():
        rel = max_rel(v, C[name])
        worst = max(worst, rel)
        print(f'{name:<28} max_abs {(v - C[name]).abs().max().item():.3e}  max_rel {rel:.3e}')
    ok = worst <= tol
    print(f'fixture {fixture_dir}: worst relative error {worst:.3e} (tolerance {tol:.0e}): {"ok" if ok else "FAIL"}')
    return ok


def truncate_cache(sampler, keep):
    """A Prefix's truncation on the Python cache: keeps the real entries of chunks `0..keep`
    (fare-wam's `KvCache::keep_chunks`; no eviction in these checks) and the next chunk starts
    at frame `keep * F`, right after them (every chunk here spans F frames)."""
    for l in sampler.cache.layers:
        l[:] = [e for e in l if e[2] == 2 and int(e[3].split()[-1]) < keep]
    sampler.fs, sampler.chunk = keep * sampler.F, keep
    sampler.pending_first = None


def teacher_forced_outputs_cached(m, run, text, lat, act_norm, noisy_v, noisy_a, tv, ta, pinned=None,
                                  discarded=None):
    """Per chunk, the video and action predictions fare's cache would give for the noisy inputs
    (one video step and one action step), with the clean chunks as history. lat [1,C,N,lh,lw],
    act_norm [1,30,N,A,1] (a pinned chunk's frame 0 zeros), noisy_v/noisy_a same shapes,
    tv/ta [n_chunks] timesteps; pinned [n_chunks] bool (default: chunk 0 only): the chunk's
    latent frame 0 is pinned (o_t as a first frame, timestep 0, zero actions). `discarded`
    {chunk c: (lat, act)}: before chunk c runs, those chunks are written and truncated away
    again (what a Prefix whose anchor is c - 1 does to the chunks executed after it)."""
    F, A = run['frame_chunk_size'], run['action_per_frame']
    n = lat.shape[2] // F
    pinned = pinned if pinned is not None else [c == 0 for c in range(n)]
    s = ChunkSampler(m, run, text, double_rope=True)
    gh, gw, p = s.gh, s.gw, s.p

    def write_real(real, acts, c):
        fs = c * F
        s._pass('video', patchify(real, p), torch.zeros(1, F * gh * gw), video_positions(F, gh, gw, fs), 2,
                f'real video {c}', need_output=False)
        s._pass('action', action_tokens(acts), torch.zeros(1, F * A), action_positions(F, A, fs), 2,
                f'real action {c}', need_output=False)
    outs_v, outs_a = [], []
    for c in range(n):
        if discarded and c in discarded:
            dl, da = discarded[c]
            for k in range(dl.shape[2] // F):
                write_real(dl[:, :, k * F:(k + 1) * F], da[:, :, k * F:(k + 1) * F], c + k)
            truncate_cache(s, c)
        fs = c * F
        real = lat[:, :, fs:fs + F]
        nvid = noisy_v[:, :, fs:fs + F].clone()
        tt = torch.full((F,), float(tv[c]))
        if pinned[c]: nvid[:, :, 0:1] = real[:, :, 0:1]; tt[0] = 0
        y = s._pass('video', patchify(nvid, p), tt.repeat_interleave(gh * gw)[None], video_positions(F, gh, gw, fs),
                    0, '')
        outs_v.append(y)
        # the predicted-video write, teacher-forced with the real latents
        s._pass('video', patchify(real, p), torch.zeros(1, F * gh * gw), video_positions(F, gh, gw, fs), 1,
                f'pred video {c}', need_output=False)
        na = noisy_a[:, :, fs:fs + F].clone()
        tt = torch.full((F,), float(ta[c]))
        if pinned[c]: na[:, :, 0:1] = 0; tt[0] = 0
        y = s._pass('action', action_tokens(na), tt.repeat_interleave(A)[None], action_positions(F, A, fs), 0, '')
        outs_a.append(y)
        s.cache.drop_predicted()
        write_real(real, act_norm[:, :, fs:fs + F], c)
    return outs_v, outs_a


def build_groups(lat, act_norm, noisy_v, noisy_a, tv, ta, F, A, pinned=None, patch=(2, 2)):
    """The training sequence's groups for a batch: lat [B,C,N,lh,lw], act_norm [B,30,N,A,1];
    noisy_* same shapes; tv/ta [B, n_chunks]; pinned [B, n_chunks] bool (default: chunk 0 of
    every row). A pinned chunk's latent frame 0 is o_t as a first frame: its noisy copy is the
    clean latent at timestep 0 and its noisy actions are zeros at timestep 0, as fare's
    generate_chunk pins them (chunk 0, and the chunk a Prefix or a Reset generates)."""
    B, _, N, lh, lw = lat.shape
    ph, pw = patch
    gh, gw = lh // ph, lw // pw
    n = N // F
    if pinned is None:
        pinned = torch.zeros(B, n, dtype=torch.bool); pinned[:, 0] = True
    groups = []
    for c in range(n):
        fs = c * F
        vp, ap = video_positions(F, gh, gw, fs), action_positions(F, A, fs)
        real = lat[:, :, fs:fs + F]
        nv = noisy_v[:, :, fs:fs + F]
        na = noisy_a[:, :, fs:fs + F]
        tvf = tv[:, c:c + 1].expand(B, F).clone()
        taf = ta[:, c:c + 1].expand(B, F).clone()
        pc = pinned[:, c]
        if bool(pc.any()):
            pv = pc.view(B, 1, 1, 1, 1).to(nv.device)
            nv = torch.cat([torch.where(pv, real[:, :, :1], nv[:, :, :1]), nv[:, :, 1:]], 2)
            na = torch.cat([torch.where(pv, torch.zeros_like(na[:, :, :1]), na[:, :, :1]), na[:, :, 1:]], 2)
            tvf[:, 0] = torch.where(pc.to(tvf.device), torch.zeros_like(tvf[:, 0]), tvf[:, 0])
            taf[:, 0] = torch.where(pc.to(taf.device), torch.zeros_like(taf[:, 0]), taf[:, 0])
        groups += [('video', patchify(real, patch), torch.zeros(B, F * gh * gw, device=lat.device), vp),
                   ('action', action_tokens(act_norm[:, :, fs:fs + F]), torch.zeros(B, F * A, device=lat.device), ap),
                   ('video', patchify(nv, patch), tvf.repeat_interleave(gh * gw, 1), vp),
                   ('action', action_tokens(na), taf.repeat_interleave(A, 1), ap)]
    return groups


def check_equivalence(seed=0, n_chunks=4, tol=1e-5):
    """Random weights at a tiny size, for each history form fare builds (Continue: one episode;
    Reset: a sequence whose chunk 0 is o_t pinned; Prefix: chunks 0..=1 kept, two more chunks
    written and truncated away, then o_t pinned at chunk 2) and for both patch sizes: the masked
    training pass gives exactly the cached chunk procedure's outputs for every chunk (video step
    and action step)."""
    torch.manual_seed(seed); torch.set_grad_enabled(False)
    worst = 0.0
    for patch in ((2, 2), (1, 1)):
        cfg = wan_config(2, 24, 2, 96, 32, 32, patch=patch)
        m = LingBot(cfg).eval()
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
        F, A, lh, lw = 2, 4, 6, 4
        run = {'lat_h': lh, 'lat_w': lw, 'frame_chunk_size': F, 'action_per_frame': A, 'guidance': 1.0,
               'action_guidance': 1.0, 'attn_window': 2 * (n_chunks + 4), 'used_action_channel_ids': ROBOTWIN_USED,
               'norm_q01': [-1.0] * 30, 'norm_q99': [1.0] * 30}
        N = n_chunks * F
        text = torch.randn(1, 8, 32)
        mask30 = torch.zeros(30, dtype=torch.bool); mask30[ROBOTWIN_USED] = True
        for form, pinned in (('continue', [True] + [False] * (n_chunks - 1)),
                             ('prefix', [True, False, True] + [False] * (n_chunks - 3)),
                             ('reset', [True] + [False] * (n_chunks - 1))):
            lat = torch.randn(1, 48, N, lh, lw)
            act = torch.randn(1, 30, N, A, 1) * mask30.view(1, 30, 1, 1, 1)
            for c, pc in enumerate(pinned):
                if pc: act[:, :, c * F] = 0
            nv, na = torch.randn_like(lat), torch.randn_like(act) * mask30.view(1, 30, 1, 1, 1)
            tv, ta = torch.rand(n_chunks) * 1000, torch.rand(n_chunks) * 1000
            discarded = None
            if form == 'prefix':
                discarded = {2: (torch.randn(1, 48, 2 * F, lh, lw), torch.randn(1, 30, 2 * F, A, 1) * mask30.view(1, 30, 1, 1, 1))}
            ref_v, ref_a = teacher_forced_outputs_cached(m, run, text, lat, act, nv, na, tv, ta, pinned, discarded)
            groups = build_groups(lat, act, nv, na, tv[None], ta[None], F, A, torch.tensor([pinned]), patch)
            mask = sequence_mask(n_chunks, F * (lh // patch[0]) * (lw // patch[1]), F * A)
            outs = m.forward_sequence(groups, text, mask, double_rope=True)
            w = 0.0
            for c in range(n_chunks):
                for ours, ref in ((outs[4 * c + 2], ref_v[c]), (outs[4 * c + 3], ref_a[c])):
                    w = max(w, ((ours - ref).abs().max() / ref.abs().max()).item())
            print(f'  patch {patch[0]}x{patch[1]}, {form:<8} history: worst relative error {w:.3e}')
            worst = max(worst, w)
    ok = worst <= tol
    print(f'training sequence vs cached chunk procedure over {n_chunks} chunks, three history forms: worst '
          f'relative error {worst:.3e} (tolerance {tol:.0e}): {"ok" if ok else "FAIL"}')
    return ok


def write_patch1_fixture(reference_dir, out):
    """A parity fixture for patch 1x1x1: the reference fixture's configuration and inputs with
    random patch-1 weights (seed 0), and the outputs this implementation computes from them
    (`crates/fare-wam/tests/fixtures/lingbot-va-tiny-patch1`)."""
    from safetensors.torch import load_file, save_file
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0); torch.set_grad_enabled(False)
    case = json.load(open(os.path.join(reference_dir, 'case_config.json')))
    cfg = wan_config(case['heads'], case['head_dim'], case['layers'], case['ffn'], case['text_dim'],
                     case['freq_dim'], patch=(1, 1))
    m = LingBot(cfg).eval()
    for p in m.parameters():
        p.add_(0.05 * torch.randn_like(p))
    m.save(os.path.join(out, 'transformer'))
    C = {k: v.float() for k, v in load_file(os.path.join(reference_dir, 'cases.safetensors')).items()}
    F = case['frame_chunk_size']
    vt = F * case['lat_h'] * case['lat_w']
    case['latent_tokens_per_chunk'] = vt
    case['cache_capacity_tokens'] = case['attn_window'] // 2 * (vt + F * case['action_per_frame'])
    json.dump(case, open(os.path.join(out, 'case_config.json'), 'w'), indent=2)
    R = dict(C)
    ours, _ = model_outputs(m, case, C)
    R.update(ours)
    save_file({k: v.contiguous() for k, v in R.items()}, os.path.join(out, 'cases.safetensors'))
    print(f'wrote {out}')
    return True


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest='cmd', required=True)
    f = sub.add_parser('check-fixture', help='reproduce a parity fixture (lingbot-va-tiny format)')
    f.add_argument('fixture'); f.add_argument('--tol', type=float, default=1e-5)
    f.add_argument('--weights', help='folder holding transformer/ (default: the fixture folder)')
    e = sub.add_parser('check-equivalence', help='masked training pass == cached chunk procedure')
    e.add_argument('--tol', type=float, default=1e-5)
    p1 = sub.add_parser('patch1-fixture', help='write the patch-1x1x1 parity fixture')
    p1.add_argument('out')
    p1.add_argument('--reference', default=os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'crates',
                                                        'fare-wam', 'tests', 'fixtures', 'lingbot-va-tiny'))
    a = ap.parse_args()
    torch.set_num_threads(2)
    if a.cmd == 'check-fixture':
        ok = check_fixture(a.fixture, a.tol, a.weights)
    elif a.cmd == 'patch1-fixture':
        ok = write_patch1_fixture(a.reference, a.out)
    else:
        ok = check_equivalence(tol=a.tol)
    sys.exit(0 if ok else 1)


if __name__ == '__main__':
    main()
