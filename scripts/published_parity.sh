#!/usr/bin/env bash
# A published architecture at full size, through the whole path a user takes (not run by the tests): import an
# mmcv checkpoint of DETR3D's or MUTR3D's layout, export it (ResNet-101 with 26 ONNX DeformConv, opset 19), and
# `startrack parity` eager torch against onnxruntime on 2 frames of a 1600x900 synthetic scene, then
# `startrack infer` on the exported graphs.
#
#   bash scripts/published_parity.sh [detr3d|mutr3d] [CKPT.pth]
#
# Without CKPT, a random checkpoint of the published layout is made (the builders of the tests: every key and
# shape of the published file, tests/helpers/published_checkpoints.py, with values that keep the forward well
# conditioned, tests/helpers/published_conditioning.py), since no published weights can be downloaded here. Its
# deformable offsets come from the conv_offset biases alone (fractional, a few pixels, masks away from 0.5): with
# random conv_offset weights a full-size random net is chaotic (eager float32 and float64 features then differ
# by 50 %, so no two float32 runs agree), while with these they agree to 3e-6 of the features' scale. WORK (default runs/published-parity) holds
# what it writes; parity's report is WORK/KIND/parity.json.
set -euo pipefail

KIND=${1:-detr3d}
CKPT=${2:-}
WORK=${WORK:-runs/published-parity}/$KIND
STARTRACK=${STARTRACK:-startrack}
PYTHON=${PYTHON:-python3}
HERE=$(cd "$(dirname "$0")" && pwd)
case "$KIND" in detr3d|mutr3d) ;; *) echo "error: KIND must be detr3d or mutr3d, not $KIND" >&2; exit 2;; esac

mkdir -p "$WORK"
if [ -z "$CKPT" ]; then
  CKPT="$WORK/random_$KIND.pth"
  if [ ! -f "$CKPT" ]; then
    echo "making a random $KIND checkpoint of the published layout: $CKPT" >&2
    $PYTHON - "$HERE/../tests/helpers" "$KIND" "$CKPT.partial" <<'EOF'
import sys
sys.path.insert(0, sys.argv[1])
from published_checkpoints import save_mmcv
from published_conditioning import conditioned_state_dict
full = dict(depth=101, width=64, layers=6, channels=256, ffn=512, levels=4, cams=6,
            queries=900 if sys.argv[2] == "detr3d" else 300)
sd = conditioned_state_dict(sys.argv[2], seed=0, **full)
for key in sd:  # offsets from the biases alone (see above)
    if key.endswith("conv_offset.weight"):
        sd[key].zero_()
save_mmcv(sys.argv[3], sd)
EOF
    mv "$CKPT.partial" "$CKPT"
  fi
fi

time $STARTRACK import-checkpoint --from "$KIND" "$CKPT" --out "$WORK/imported.pt" --image-size 1600x900
time $STARTRACK export --ckpt "$WORK/imported.pt" --out "$WORK/onnx" --force
[ -d "$WORK/scene" ] || $STARTRACK synth --out "$WORK/scene" --scenes 1 --frames 2 --width 1600 --height 900 \
  --seed 2000
time $STARTRACK parity --ckpt "$WORK/imported.pt" --onnx "$WORK/onnx" --scene "$WORK/scene/synth-s2000-000" \
  --report "$WORK/parity.json"
time $STARTRACK infer --onnx "$WORK/onnx" --scene "$WORK/scene/synth-s2000-000" --out "$WORK/tracks.json"
