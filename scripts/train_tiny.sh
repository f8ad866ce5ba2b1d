#!/usr/bin/env bash
# The long run behind the shipped tiny checkpoint: synthetic data, the paper's three training stages, export,
# and a score on held-out scenes. Not run by the tests; hours on a CPU (see STEP TIME below).
#
#   stage 1  MUTR3D baseline: everything but the LMM and the track embedding (both kept at their exact identity
#            start, so this is a tracker "without LMM").
#   stage 2  LMM pretraining (paper Sec. IV-A): track the training scenes with the stage-1 model, store
#            (query at t, object and ego transforms, the same track's query at t+1) and fit only the LMM by MSE.
#   stage 3  STAR-Track: everything but backbone + FPN (the paper keeps them fixed), LMM and embedding learning.
#
# Every stage is restartable: run the script again and a stage whose checkpoint exists resumes (--resume) or,
# when finished, is skipped. Multi-GPU: replace `startrack train` by
#   torchrun --nproc_per_node G -m runtime train ...   (one clip per GPU and step; NCCL; same checkpoint).
#
# STEP TIME (tiny preset, one 3-frame clip a step, 1 CPU thread of an AMD EPYC with AVX-512 BF16):
#   0.85 s with bf16 autocast (the default), 1.39 s in fp32 (--no-bf16). 20 scenes x 38 clips = 760 clips,
#   so STAGE1_STEPS=20000 is ~26 epochs (the paper trains 24) and ~5 h.
set -euo pipefail

WORK=${WORK:-runs/tiny}
SCENES=${SCENES:-20}               # training scenes
VAL_SCENES=${VAL_SCENES:-2}        # held-out scenes (another seed)
FRAMES=${FRAMES:-40}               # 0.5 s apart, 20 s like a nuScenes scene
STAGE1_STEPS=${STAGE1_STEPS:-20000}
LMM_STEPS=${LMM_STEPS:-2000}
STAGE3_STEPS=${STAGE3_STEPS:-5000}
THREADS=${THREADS:-$(nproc)}
STARTRACK=${STARTRACK:-startrack}

mkdir -p "$WORK"
[ -d "$WORK/train" ] || $STARTRACK synth --out "$WORK/train" --scenes "$SCENES" --frames "$FRAMES" --seed 1
[ -d "$WORK/val" ] || $STARTRACK synth --out "$WORK/val" --scenes "$VAL_SCENES" --frames "$FRAMES" --seed 2

# train_stage OUT STEPS ARGS...: start the stage, or resume it when OUT exists (a finished stage returns at once).
train_stage() {
  local out=$1 steps=$2
  shift 2
  if [ -f "$out" ]; then
    $STARTRACK train --data "$WORK/train" --out "$out" --resume --steps "$steps" --threads "$THREADS"
  else
    $STARTRACK train --data "$WORK/train" --out "$out" --steps "$steps" --threads "$THREADS" "$@"
  fi
}

train_stage "$WORK/stage1_baseline.pt" "$STAGE1_STEPS" --config tiny --lr 2e-4 --freeze lmm --freeze track_embedding
[ -f "$WORK/stage2_lmm.pt" ] || $STARTRACK train --pretrain-lmm --init "$WORK/stage1_baseline.pt" \
  --data "$WORK/train" --out "$WORK/stage2_lmm.pt" --steps "$LMM_STEPS" --lr 1e-3 --threads "$THREADS"
train_stage "$WORK/stage3_startrack.pt" "$STAGE3_STEPS" --init "$WORK/stage2_lmm.pt" --lr 2e-4 --freeze backbone

$STARTRACK export --ckpt "$WORK/stage3_startrack.pt" --out "$WORK/artifacts"
results=()
for scene in "$WORK"/val/*/; do
  name=$(basename "$scene")
  $STARTRACK infer --onnx "$WORK/artifacts" --scene "$scene" --out "$WORK/tracks-$name.json"
  results+=(--results "$WORK/tracks-$name.json")
done
$STARTRACK eval "${results[@]}" --scenes "$WORK/val" --out "$WORK/val-metrics.json"
