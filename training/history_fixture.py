"""Writes the history-forms fixture: for one recorded demo, the training sequence train.py builds
for each history form (Continue, Prefix, Reset), as what cache construction consumes per chunk
(its real latents, pinned first frame included; the executed actions in robot units, a pinned
chunk's pinned steps included; the frame it starts at; whether it is pinned).

The Rust test `history_forms` (tests/tests/server/history_forms.rs) runs the same demo through
fare's episode code, committing the same revision at the same chunk, and checks that the cache
fare builds holds exactly these chunks: the server and the trainer build every history shape
by the same rules (pins, positions, VAE restart, pinned action steps).

    record --episodes 1 --seed 3 --out DEMO --top 64x64 --wrist 32x32 --action-per-frame 16
    python training/history_fixture.py --model models/bench-v3 --data DEMO --out tests/fixtures/history-forms

Forms (the revision is made when the chunk after `at_chunk` is generated; o_t is the keyframe
the robot reached then, keyframe 4 + 8 * at_chunk = 4j):
- continue: no revision;
- prefix: anchor 0 at chunk 2 (chunks 1 and 2 dropped, o_t pinned at frame 2);
- reset: at chunk 1 (o_t pinned at frame 0 on an empty cache)."""
import argparse
import json
import os
import sys

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import lingbot_torch as lb  # noqa: E402
import train as tr  # noqa: E402

FORMS = {'continue': {}, 'prefix': {'at_chunk': 2, 'anchor': 0}, 'reset': {'at_chunk': 1}}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--model', required=True, help='checkpoint folder (vae/, stats.json)')
    ap.add_argument('--data', required=True, help='a recorded dataset; its first episode is the demo')
    ap.add_argument('--out', required=True)
    a = ap.parse_args()
    torch.set_num_threads(2)
    from diffusers import AutoencoderKLWan
    from tqdm import tqdm
    stats = json.load(open(os.path.join(a.model, 'stats.json')))
    run = stats['run']
    A, F = run['action_per_frame'], run['frame_chunk_size']
    meta, eps = tr.load_dataset(a.data, 1)
    ep = eps[0]
    vae = AutoencoderKLWan.from_pretrained(os.path.join(a.model, 'vae')).eval()
    mean, std = torch.tensor(vae.config.latents_mean), torch.tensor(vae.config.latents_std)
    codec = lb.ActionCodec(run['used_action_channel_ids'], run['norm_q01'], run['norm_q99'])
    streams, _ = tr.encode_streams(vae, [ep], A, F, tqdm)
    ss = {j: tr.Stream(mu, p, mean, std, codec, A, F) for j, (mu, p) in streams[0].items()}
    whole, restarts = ss[0], {j: x for j, x in ss.items() if j}
    tensors, info = {}, {'seed': ep['seed'], 'model': a.model, 'forms': {}}
    for form, spec in FORMS.items():
        j = 1 + F * spec['at_chunk'] if 'at_chunk' in spec else None
        pieces, pinned = tr.form_pieces(form, whole, restarts, spec.get('anchor'), j)
        lat, ex = [], []
        for st, c0, nc in pieces:
            for c in range(c0, c0 + nc):
                l = st.lat[:, c * F:(c + 1) * F].float()
                an = st.an[:, c * F:(c + 1) * F].clone()
                if c == 0:
                    an[:, 0] = 0  # a pinned frame's actions: the model's (normalised zeros)
                lat.append(l)
                ex.append(codec.denormalize(an[None]).permute(1, 2, 0).reshape(F * A, -1))
        n = len(pinned)
        tensors[f'{form}.latents'] = torch.stack(lat).contiguous()            # [n, 48, F, lh, lw]
        tensors[f'{form}.executed'] = torch.stack(ex).contiguous()            # [n, F*A, 16] robot units
        tensors[f'{form}.frame_start'] = torch.arange(n, dtype=torch.int64) * F
        tensors[f'{form}.pinned'] = torch.tensor(pinned, dtype=torch.uint8)
        info['forms'][form] = dict(spec, j=j, chunks=n)
        print(f'{form}: {n} chunks, pinned {pinned}')
    os.makedirs(a.out, exist_ok=True)
    save_file(tensors, os.path.join(a.out, 'history_forms.safetensors'), metadata={'info': json.dumps(info)})
    json.dump(info, open(os.path.join(a.out, 'history_forms.json'), 'w'), indent=1)
    print(f'wrote {a.out}/history_forms.safetensors')


if __name__ == '__main__':
    main()
