#!/usr/bin/env bash
# The recipe of models/bench-v3: records its three datasets with fare-sim (seeds below 1000,
# the evaluation seeds start at 1000) and trains it in two stages, resumably, with the state
# in $WORK/state1 and $WORK/state2 and the checkpoint in $WORK/ckpt.
#
#   cargo build --release -p fare-sim --example record
#   WORK=/work/bench-v3 training/bench-v3.sh          # about 2 GB of data, about 4 h on 2 cores
#
# Run it again after an interruption: the recorded data is kept and training resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:?WORK: a folder for the data, the state and the checkpoint}
PY=${PYTHON:-.venv-train/bin/python}
RECORD=${RECORD:-target/release/examples/record}
C=(--top 64x64 --wrist 32x32 --action-per-frame 16 --seed 0 --seed-end 1000)
[ -f "$WORK/data/home/meta.json" ] || "$RECORD" --episodes 900 --out "$WORK/data/home" "${C[@]}"
[ -f "$WORK/data/displaced/meta.json" ] || "$RECORD" --episodes 800 --out "$WORK/data/displaced" "${C[@]}" --displaced-start 1.0
[ -f "$WORK/data/pushed/meta.json" ] || "$RECORD" --episodes 800 --out "$WORK/data/pushed" "${C[@]}" --perturb 1.0
# Stage 1: 5000 steps from random weights.
"$PY" training/train.py --data "$WORK/data/home" "$WORK/data/displaced" "$WORK/data/pushed" \
  --out "$WORK/ckpt1" --resume "$WORK/state1" --seed 0 --vae-from models/bench-v3 \
  --steps 5000 --eval-every 1000 "$@"
# Stage 2: 2500 more steps from stage 1's weights, a new warm-up and cosine from lr 3e-4 (the
# same seed, hence the same text embedding; the encoded streams are reused, not re-encoded).
mkdir -p "$WORK/state2"
[ -f "$WORK/state2/streams.pt" ] || ln -f "$WORK/state1/streams.pt" "$WORK/state2/streams.pt"
"$PY" training/train.py --data "$WORK/data/home" "$WORK/data/displaced" "$WORK/data/pushed" \
  --out "$WORK/ckpt" --resume "$WORK/state2" --seed 0 --vae-from models/bench-v3 \
  --init-transformer "$WORK/ckpt1" --steps 2500 --lr 3e-4 --eval-every 1250 "$@"
