#!/usr/bin/env bash
# A published architecture at full size, through the whole path a user takes (not run by the tests): import an
# mmcv checkpoint of DETR3D's or MUTR3D's layout, export it (ResNet-101 with 26 ONNX DeformConv, opset 19), and
# `startrack parity` eager torch against onnxruntime on 2 frames of a 1600x900 synthetic scene.
#
#   bash scripts/published_parity.sh [detr3d|mutr3d] [CKPT.pth]
#
# Without CKPT, a random checkpoint of the published layout is made (the builder of the tests,
# tests/helpers/published_checkpoints.py: every key and shape of the published file, weights at a trained
# net's scales), since no published weights can be downloaded here. WORK (default runs/published-parity) holds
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
from published_checkpoints import detr3d_state_dict, mutr3d_state_dict, save_mmcv
build = detr3d_state_dict if sys.argv[2] == "detr3d" else mutr3d_state_dict
save_mmcv(sys.argv[3], build("random", seed=0))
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
