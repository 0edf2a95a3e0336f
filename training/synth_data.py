"""Writes a few synthetic pick-and-place episodes in the bench data format (the format fare-sim
records, see training/README.md), for developing and smoke-testing the trainer without the
simulator. Not a simulator: a scripted 2D scene (red block, green pad, the right arm's end
effector as a blue disc whose size shows its height), rendered at the requested sizes.

    python training/synth_data.py --out /tmp/bench-synth --episodes 8 --seed 0"""
import argparse
import json
import os

import numpy as np
import torch
from safetensors.torch import save_file

INSTRUCTION = 'put the red block on the green pad'


def render_top(size, block, pad, ee, z, grip):
    img = np.full((size, size, 3), 90, np.uint8)
    yy, xx = np.mgrid[0:size, 0:size] / size

    def square(c, half, col):
        m = (abs(xx - c[0]) < half) & (abs(yy - c[1]) < half)
        img[m] = col
    square(pad, 0.09, (40, 170, 60))
    square(block, 0.05, (200, 40, 40))
    r = 0.04 + 0.05 * z
    m = (xx - ee[0]) ** 2 + (yy - ee[1]) ** 2 < r * r
    img[m] = (40, 60, 220) if grip < 0.5 else (220, 220, 40)
    return img


def crop(img, c, out):
    """A wrist-like view: a window around c, nearest-neighbour resized to out x out."""
    n = img.shape[0]
    half = n // 4
    cx, cy = int(c[0] * n), int(c[1] * n)
    pad = np.pad(img, ((half, half), (half, half), (0, 0)), constant_values=30)
    win = pad[cy:cy + 2 * half, cx:cx + 2 * half]
    idx = (np.arange(out) * (2 * half) / out).astype(int)
    return win[idx][:, idx]


def episode(rng, top, wrist, keyframe_every=4):
    block = rng.uniform(0.2, 0.8, 2); pad = rng.uniform(0.2, 0.8, 2)
    while np.linalg.norm(block - pad) < 0.3:
        pad = rng.uniform(0.2, 0.8, 2)
    ee = np.array([0.5, 0.9]); z = 1.0; grip = 0.0
    left = np.array([0.1, 0.5, 0.3, 0, 0, 0, 1, 0.0])
    waypoints = [(block, 1.0, 0.0), (block, 0.0, 0.0), (block, 0.0, 1.0), (block, 1.0, 1.0),
                 (pad, 1.0, 1.0), (pad, 0.2, 1.0), (pad, 0.2, 0.0), (pad, 1.0, 0.0)]
    actions, phases, frames, progress = [], [], [], []
    carried = False

    def obs():
        t = render_top(top, block, pad, ee, z, grip)
        return t, crop(t, [0.1, 0.5], wrist), crop(t, ee, wrist)
    frames.append(obs()); progress.append(0.0)
    step = 0
    for ph, (target, tz, tg) in enumerate(waypoints):
        for _ in range(200):
            d = np.append(target - ee, tz - z)
            if np.linalg.norm(d) < 0.02 and abs(grip - tg) < 0.05:
                break
            mv = d / max(1.0, np.linalg.norm(d) / 0.04)
            ee = ee + mv[:2] + rng.normal(0, 0.002, 2); z = float(np.clip(z + mv[2], 0, 1))
            grip = grip + np.clip(tg - grip, -0.25, 0.25)
            if ph == 2 and grip > 0.9: carried = True
            if ph == 6 and grip < 0.1: carried = False
            if carried: block = ee.copy()
            right = np.array([ee[0], ee[1], z, 0, 0, 0, 1, grip])
            actions.append(np.concatenate([left, right])); phases.append(ph)
            step += 1
            if step % keyframe_every == 0:
                frames.append(obs()); progress.append((ph + 1) / len(waypoints))
    return frames, np.array(actions, np.float32), np.array(phases, np.uint8), np.array(progress, np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', required=True); ap.add_argument('--episodes', type=int, default=8)
    ap.add_argument('--seed', type=int, default=0); ap.add_argument('--top', type=int, default=64)
    ap.add_argument('--wrist', type=int, default=32)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    rng = np.random.default_rng(a.seed)
    eps = []
    for i in range(a.episodes):
        frames, actions, phases, progress = episode(rng, a.top, a.wrist)
        t = {f'view_{n}': torch.from_numpy(np.ascontiguousarray(np.stack([f[j] for f in frames]))) for j, n in enumerate(['top', 'left', 'right'])}
        t.update(actions=torch.from_numpy(actions), phase=torch.from_numpy(phases), progress=torch.from_numpy(progress))
        name = f'ep_{i:05d}.safetensors'
        save_file(t, os.path.join(a.out, name))
        eps.append({'file': name, 'steps': len(actions), 'keyframes': len(frames), 'success': True, 'seed': a.seed * 1000 + i})
    meta = {'instruction': INSTRUCTION, 'cameras': [{'name': 'top', 'height': a.top, 'width': a.top},
                                                    {'name': 'left', 'height': a.wrist, 'width': a.wrist},
                                                    {'name': 'right', 'height': a.wrist, 'width': a.wrist}],
            'action_channels': 16, 'action_per_frame': 16, 'keyframe_every': 4, 'synthetic': True, 'episodes': eps}
    json.dump(meta, open(os.path.join(a.out, 'meta.json'), 'w'), indent=1)
    print(f'{a.episodes} episodes, steps {[e["steps"] for e in eps]} -> {a.out}')


if __name__ == '__main__':
    main()
