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
# BatchNorm statistics are calibrated on the scene's first frame, as a trained network's are on its data. Two
# feedback loops of a random full-size net amplify float32 rounding without bound, so they are cut the same way:
# the deformable offsets come from the conv_offset biases alone (with random conv_offset weights, eager float32
# and float64 features differ by 50 %), and so do the decoder's reference-point updates, the centre rows of the
# regression branches (with random weights, a random net's spatially white features make the refinement loop
# chaotic: eager float32 is then 0.85 from float64 on the decoder's query features, far past the 2e-3 that
# parity allows, whatever runs the graph). The small-size tests (tests/startrack_model/test_published_parity.py)
# check query-dependent offsets and refinement against a float64 reference. WORK (default runs/published-parity)
# holds what it writes; parity's report is WORK/KIND/parity.json.
set -euo pipefail

KIND=${1:-detr3d}
CKPT=${2:-}
WORK=${WORK:-runs/published-parity}/$KIND
STARTRACK=${STARTRACK:-startrack}
PYTHON=${PYTHON:-python3}
HERE=$(cd "$(dirname "$0")" && pwd)
case "$KIND" in detr3d|mutr3d) ;; *) echo "error: KIND must be detr3d or mutr3d, not $KIND" >&2; exit 2;; esac

mkdir -p "$WORK"
[ -d "$WORK/scene" ] || $STARTRACK synth --out "$WORK/scene" --scenes 1 --frames 2 --width 1600 --height 900 \
  --seed 2000
if [ -z "$CKPT" ]; then
  CKPT="$WORK/random_$KIND.pth"
  if [ ! -f "$CKPT" ]; then
    echo "making a random $KIND checkpoint of the published layout: $CKPT" >&2
    $PYTHON - "$HERE/../tests/helpers" "$KIND" "$CKPT.partial" "$WORK/scene/synth-s2000-000" <<'EOF'
import sys
sys.path.insert(0, sys.argv[1])
from published_checkpoints import save_mmcv
from published_conditioning import conditioned_state_dict
from runtime.scenes.reader import read_scene
from runtime.tracking.model_config import PRESETS
from runtime.tracking.preprocess import preprocess_frame
kind = sys.argv[2]
scene = read_scene(sys.argv[4])
config = {**PRESETS[f"{kind}_r101"].to_dict(), "image_width": 1600, "image_height": 900}
images, lidar2img = preprocess_frame(scene, scene.frames[0], config)
full = dict(depth=101, width=64, layers=6, channels=256, ffn=512, levels=4, cams=6,
            queries=900 if kind == "detr3d" else 300)
sd = conditioned_state_dict(kind, seed=0, images=images, lidar2img=lidar2img, offsets_from_bias=True,
                            refine_from_bias=True, spread_labels=False, **full)
save_mmcv(sys.argv[3], sd)
EOF
    mv "$CKPT.partial" "$CKPT"
  fi
fi

time $STARTRACK import-checkpoint --from "$KIND" "$CKPT" --out "$WORK/imported.pt" --image-size 1600x900
time $STARTRACK export --ckpt "$WORK/imported.pt" --out "$WORK/onnx" --force
time $STARTRACK parity --ckpt "$WORK/imported.pt" --onnx "$WORK/onnx" --scene "$WORK/scene/synth-s2000-000" \
  --report "$WORK/parity.json"
time $STARTRACK infer --onnx "$WORK/onnx" --scene "$WORK/scene/synth-s2000-000" --out "$WORK/tracks.json"
