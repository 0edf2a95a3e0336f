#!/usr/bin/env bash
# Training smoke test (`.ci/run` runs it): a few steps on a handful of episodes that fare-sim's
# expert records; fails unless the VAE, video and action losses go down, fare serves the written
# checkpoint (warm-up runs one whole chunk: encode, generate, decode) and `fare-lab demo` runs a
# short closed-loop episode on fare-sim over gRPC with it. Also: a tiny run interrupted
# half-way and resumed (--resume) must give the uninterrupted run's weights bit for bit.
#
#   training/smoke.sh                         # makes the ignored .venv-train/ on first use
#   PYTHON=path/to/python training/smoke.sh   # any python with training/requirements.txt
#
# Needs `cargo build -p fare-cli -p fare-lab` and `cargo build -p fare-sim --example record`
# (or FARE=path/to/fare FARE_LAB=path/to/fare-lab RECORD=path/to/record). Everything is
# written under a temporary folder (kept with KEEP=1). About 20 s on two cores once the venv exists.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PYTHON:-}" ]; then
  [ -x .venv-train/bin/python ] || python3 -m venv .venv-train
  .venv-train/bin/pip install -q -r training/requirements.txt
  PYTHON=.venv-train/bin/python
fi
PY=$PYTHON
FARE=${FARE:-target/debug/fare}
FARE_LAB=${FARE_LAB:-target/debug/fare-lab}
RECORD=${RECORD:-target/debug/examples/record}
TMP=$(mktemp -d)
[ "${KEEP:-0}" = 1 ] || trap 'kill ${SERVER:-} 2>/dev/null || true; rm -rf "$TMP"' EXIT
[ -x "$FARE" ] || { echo "smoke: $FARE missing: cargo build -p fare-cli" >&2; exit 1; }
[ -x "$FARE_LAB" ] || { echo "smoke: $FARE_LAB missing: cargo build -p fare-lab" >&2; exit 1; }
[ -x "$RECORD" ] || { echo "smoke: $RECORD missing: cargo build -p fare-sim --example record" >&2; exit 1; }

echo "== check: the masked training sequence computes what the cached chunk procedure does"
"$PY" training/lingbot_torch.py check-equivalence

echo "== five expert episodes from fare-sim at the bench sizes, and a short training run"
"$RECORD" --episodes 5 --out "$TMP/data" --seed 1 --top 64x64 --wrist 32x32 --action-per-frame 16 \
  --displaced-start 0.4 --perturb 0.5
"$PY" training/train.py --data "$TMP/data" --out "$TMP/ckpt" --seed 0 --holdout 1 \
  --vae-base 4 --vae-dec-base 4 --vae-steps 6 --vae-batch 2 --vae-lr 3e-3 \
  --layers 2 --heads 2 --head-dim 48 --ffn 192 --steps 25 --batch 2 --lr 2e-3 --warmup 1 \
  --video-steps 2 --action-steps 3

echo "== resuming: a tiny run stopped half-way and resumed gives the uninterrupted run's weights"
TINY=(--data "$TMP/data" --seed 0 --holdout 1 --vae-from "$TMP/ckpt" --layers 1 --heads 2 --head-dim 24
      --ffn 48 --steps 6 --batch 2 --lr 2e-3 --warmup 1 --video-steps 1 --action-steps 1)
"$PY" training/train.py "${TINY[@]}" --out "$TMP/whole" > "$TMP/whole.log" 2>&1
"$PY" training/train.py "${TINY[@]}" --out "$TMP/split" --resume "$TMP/state" --stop-at-step 3 > "$TMP/split1.log" 2>&1
grep -q "stopped at step 3 of 6" "$TMP/split/train_log.txt" || { cat "$TMP/split1.log"; echo "smoke: the first half did not stop at step 3" >&2; exit 1; }
"$PY" training/train.py "${TINY[@]}" --out "$TMP/split" --resume "$TMP/state" > "$TMP/split2.log" 2>&1
grep -q "resumed from .* at step 3" "$TMP/split/train_log.txt" || { cat "$TMP/split2.log"; echo "smoke: the second half did not resume" >&2; exit 1; }
"$PY" - "$TMP/whole" "$TMP/split" <<'EOF'
import json, sys
from safetensors.torch import load_file
w, s = (load_file(f'{d}/transformer/diffusion_pytorch_model.safetensors') for d in sys.argv[1:])
diff = max((w[k] - s[k]).abs().max().item() for k in w)
hw, hs = (json.load(open(f'{d}/loss_history.json'))['transformer'] for d in sys.argv[1:])
print(f'resumed vs uninterrupted: {len(w)} tensors, largest difference {diff:.3e}; losses equal: {hw == hs}')
sys.exit(0 if diff == 0 and hw == hs and set(w) == set(s) else 'smoke: the resumed run differs')
EOF

echo "== the losses went down"
"$PY" - "$TMP/ckpt/loss_history.json" <<'EOF'
import json, sys
h = json.load(open(sys.argv[1]))
def drop(rows, col, k):
    first = sum(r[col] for r in rows[:k]) / k; last = sum(r[col] for r in rows[-k:]) / k
    return first, last
fails = []
for name, rows, col, k in [('vae reconstruction', h['vae'], 1, 2), ('transformer video', h['transformer'], 1, 5),
                           ('transformer action', h['transformer'], 2, 5)]:
    first, last = drop(rows, col, k)
    print(f'{name}: first {first:.4f} -> last {last:.4f}')
    if not last < first:
        fails.append(name)
sys.exit(f'loss did not go down: {fails}' if fails else 0)
EOF

echo "== fare serves the checkpoint"
# A port the system picks (the address is read back from the log), so that the checks
# running beside this one in `.ci/run` can never take it first.
"$FARE" serve --config "$TMP/ckpt/fare.toml" --bind 127.0.0.1:0 > "$TMP/serve.log" 2>&1 &
SERVER=$!
ADDR=
for _ in $(seq 1 300); do
  ADDR=${ADDR:-$(sed -n 's/^.*: listening on \([0-9.:]*\).*$/\1/p' "$TMP/serve.log" | head -1)}
  if [ -n "$ADDR" ] && "$FARE" health --server "http://$ADDR" > /dev/null 2>&1; then break; fi
  kill -0 "$SERVER" 2>/dev/null || { cat "$TMP/serve.log"; echo "smoke: fare serve exited" >&2; exit 1; }
  sleep 1
done
PORT=${ADDR##*:}
"$FARE" health --server "http://127.0.0.1:$PORT"
INSTR=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['instruction'])" "$TMP/data/meta.json")
"$FARE_LAB" demo --server "http://127.0.0.1:$PORT" --chunks 3 --instruction "$INSTR" --no-fare
kill "$SERVER"; wait "$SERVER" 2>/dev/null || true
echo "smoke: ok"
