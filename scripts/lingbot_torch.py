"""fare against PyTorch: parity, PyTorch's own bf16 error, speed, and extra parity fixtures.

The command-line front end of the project's one PyTorch implementation of the LingBot-VA
transformer and its chunk procedure, training/lingbot_torch.py (the one the trainer trains);
this file holds no model code.

Four uses (and a matmul probe):
  check --fixture DIR      run a parity fixture's cases (crates/fare-wam/tests/fixtures/lingbot-va-tiny)
                           and compare every output with the recorded reference outputs; this is
                           what shows that the implementation computes the reference function (~1e-6).
  time --ckpt DIR          time the chunk procedure on a checkpoint folder (transformer/ with
                           config.json + safetensors under the reference names), e.g. one that
                           `fare init-tiny --preset small` (seed 0, the weights `fare bench` times)
                           wrote: the PyTorch side of fare's side-by-side speed comparison. It runs
                           every pass of the reference procedure in full (none of fare's savings).
                           The cost does not depend on the values, so the inputs are random.
  make-fixture             write a fixture for a run the reference fixture does not cover (e.g.
                           crates/fare-wam/tests/fixtures/lingbot-va-tiny-evict, its README has
                           the command).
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

check, yardstick and make-fixture run the reference procedure in full too, with RoPE in
float64; the conventions are docs/design/spec.md §2's (see training/lingbot_torch.py).

Needs torch and safetensors (training/requirements.txt). CI does not run it.
"""
import argparse
import json
import os
import sys
import time

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'training'))
import lingbot_torch as lb  # noqa: E402


def cmd_check(a):
    torch.set_grad_enabled(False)
    ours, C, _ = lb.fixture_outputs(a.fixture, a.weights, reference_work=True)
    worst = 0.0
    for name, v in ours.items():
        rel = lb.max_rel(v, C[name])
        worst = max(worst, rel)
        print(f'{name:<24} max_rel {rel:.3e}')
    print(f'worst {worst:.3e}: ' + ('parity passed' if worst <= 1e-4 else 'PARITY FAILED'))
    return 0 if worst <= 1e-4 else 1


def cmd_yardstick(a):
    torch.set_grad_enabled(False)
    ours, C, _ = lb.fixture_outputs(a.fixture, a.weights, bf16=True, reference_work=True)
    tensors = {}
    for name, v in ours.items():
        tensors[name] = lb.max_rel(v, C[name])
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
    model = lb.LingBot.load(os.path.join(a.ckpt, 'transformer')).eval()
    if a.bf16:
        model.bf16_linear_weights()
    model.to(dev)
    cfg = model.cfg
    # Factory calls inside the procedure (positions, masks, schedules) follow the device; the
    # random inputs are drawn on the CPU from one seeded generator and moved, so a GPU run
    # sees the CPU run's inputs.
    torch.set_default_device(dev)
    g = torch.Generator(device='cpu').manual_seed(0)
    rn = lambda *shape: torch.randn(*shape, generator=g, device='cpu').to(dev)
    sync = torch.cuda.synchronize if dev.type == 'cuda' else (lambda: None)
    F, A, ch = 2, a.action_per_frame, cfg['in_channels']
    run = dict(lat_h=a.lat_h, lat_w=a.lat_w, frame_chunk_size=F, action_per_frame=A, video_steps=a.video_steps,
               action_steps=a.action_steps, guidance=a.guidance, action_guidance=1.0, video_shift=5.0,
               action_shift=1.0, attn_window=a.attn_window, used_action_channel_ids=lb.ROBOTWIN_USED,
               norm_q01=lb.ROBOTWIN_Q01, norm_q99=lb.ROBOTWIN_Q99)
    td = cfg['text_dim']
    text, negative = rn(1, a.text_len, td), rn(1, a.text_len, td)
    init = rn(1, ch, 1, a.lat_h, a.lat_w)
    s = lb.ChunkSampler(model, run, text, negative, double_rope=True, reference_work=True)
    ctx = torch.autocast(dev.type, dtype=torch.bfloat16) if a.bf16 else torch.autocast(dev.type, enabled=False)
    times = []
    with ctx:
        for c in range(a.chunks):
            nv = rn(1, ch, F, a.lat_h, a.lat_w)
            na = rn(1, cfg['action_dim'], F, A, 1)
            real = rn(1, ch, 1 if c == 0 else F, a.lat_h, a.lat_w)
            executed = 0.1 * rn(len(lb.ROBOTWIN_USED), F, A)
            sync()
            t0 = time.perf_counter()
            s.generate(nv, na, init if c == 0 else None)
            s.construct(real, executed)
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
    model = lb.LingBot.load(os.path.join(a.weights, 'transformer')).eval()
    cfg = model.cfg
    base = json.load(open(os.path.join(a.weights, 'case_config.json')))
    A, lh, lw, F = a.action_per_frame, a.lat_h, a.lat_w, 2
    ph, pw = model.patch
    ch, ad = cfg['in_channels'], cfg['action_dim']
    lat_tok = F * (lh // ph) * (lw // pw)
    act_tok = F * A
    cap = (a.attn_window // 2) * (lat_tok + act_tok)
    g = torch.Generator().manual_seed(a.seed)
    td = cfg['text_dim']
    tl = 8
    C = {'text_emb': torch.randn(1, tl, td, generator=g), 'negative_text_emb': torch.randn(1, tl, td, generator=g),
         'chunk0.init_latent': torch.randn(1, ch, 1, lh, lw, generator=g)}
    for c in range(a.chunks):
        C[f'chunk{c}.noise_video'] = torch.randn(1, ch, F, lh, lw, generator=g)
        C[f'chunk{c}.noise_action'] = torch.randn(1, ad, F, A, 1, generator=g)
        C[f'chunk{c}.real_latents'] = torch.randn(1, ch, a.first_real_frames if c == 0 else F, lh, lw, generator=g)
        C[f'chunk{c}.executed_actions'] = 0.1 * torch.randn(len(base['used_action_channel_ids']),
                                                            1 + a.first_real_frames if c == 0 else F, A, generator=g)
    use_cfg = a.guidance > 1 or a.action_guidance > 1
    run = dict(base, lat_h=lh, lat_w=lw, action_per_frame=A, video_steps=a.video_steps, action_steps=a.action_steps,
               guidance=a.guidance, action_guidance=a.action_guidance, attn_window=a.attn_window, chunks=a.chunks, seed=a.seed,
               latent_tokens_per_chunk=lat_tok, action_tokens_per_chunk=act_tok, cache_capacity_tokens=cap, use_cfg=use_cfg,
               text_len=tl, first_real_frames=a.first_real_frames)
    out, events = lb.run_episode(model, run, C, a.chunks, reference_work=True)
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
