#!/usr/bin/env bash
# The run behind the shipped tiny model (artifacts/tiny.pt, artifacts/tiny/): synthetic data, the paper's training
# stages, the tracker thresholds chosen on a validation split, the ablation, export, and held-out scores.
# Not run by the tests. Resumable: run it again and each finished step is skipped, a started stage resumes.
# A finished step is known by its output file alone, so to redo a stage with other options, move its
# outputs and those of every later step aside (or use a new WORK); the script does not compare options.
#
#   data     120 training scenes (seeds 11 and 12) at the default 800x450, which the model sees resized to
#            352x192 exactly as at inference; 12 validation scenes (seed 3000) for the tracker settings (on 4,
#            the two stage-3 seeds differed by 0.021 AMOTA); 8 held-out scenes (seed 2000) scored once at the
#            end. The demo's seed is 1000.
#   stage 1  detection on single frames (--clip-len 1: DETR3D needs no clips, each step costs a third), from
#            scratch, with the dense auxiliary loss when AUX_WEIGHT > 0 (training only; not in any graph).
#   stage 1  continued: --resume to STAGE1_RESUME_STEPS (the cosine schedule restarts from the saved state).
#   stage 1b a second single-frame schedule from the stage-1 weights (a fresh optimiser and warmup), with
#            DN_QUERIES denoising queries a frame (DN-DETR; training only, not in any graph) when > 0;
#            then --resume to each of STAGE1B_RESUME_STEPS in turn (warm restarts of its cosine schedule).
#   choose   birth/keep and the duplicate-suppression radius (nms_radius, 0 = MUTR3D's lifecycle): the setting
#            with the best AMOTA on the validation split (never the held-out one); ties go to the higher birth,
#            then to the smaller radius, so MUTR3D's 0.4/0.35 without suppression wins when nothing scores.
#            On the final model, then, the written score's decay with range (score_range_scale, 0 = off).
#   stage 2  LMM pretraining (paper Sec. IV-A) on the tracks of the stage-1 model without LMM.
#   stage 3  STAR-Track: 3-frame clips with the backbone + FPN fixed (paper), LMM and track embedding learning,
#            the backbone features read from a cache filled on first use (the same loss as live features). Each
#            carried track is left out of the next frame with probability TRACK_DROP, so the detection queries
#            keep learning to find tracked objects (at MUTR3D's 0.1 a longer stage 3 stops births).
#   ablate   the same stage 3 without the LMM (kept at its exact identity) and without the track embedding
#            (kept at its exact identity), over SEEDS, scored on the held-out split.
#
# A toy run that checks the whole script in about 3 minutes (a few-step model keeps no track at birth 0.4, and
# LMM pretraining needs tracks, so its grid has a low birth):
#   WORK=/tmp/toy SCENES_PER_SEED=1 VAL_SCENES=1 HELDOUT_SCENES=1 FRAMES=4 LMM_SCENES=1 STAGE1_STEPS=3 \
#   STAGE1_RESUME_STEPS=4 STAGE1B_STEPS=3 STAGE1B_RESUME_STEPS=4 LMM_STEPS=3 STAGE3_STEPS=3 GRID=0.02/0.01 \
#   NMS_GRID="0 2" SCALE_GRID="0 80" bash scripts/train_tiny.sh
#
# Times on 2 cores (Xeon with AMX, bf16): see artifacts/README.md and docs/experiments.md. Where bfloat16 is not native (AVX2 only),
# startrack train runs float32, and the script is estimated there at about 6.5 h (the same file).
set -euo pipefail

WORK=${WORK:-runs/tiny}
SCENES_PER_SEED=${SCENES_PER_SEED:-60}  # training scenes from each of the seeds 11 and 12
VAL_SCENES=${VAL_SCENES:-12}
HELDOUT_SCENES=${HELDOUT_SCENES:-8}
FRAMES=${FRAMES:-40}  # 0.5 s apart: 20 s, like a nuScenes scene
LMM_SCENES=${LMM_SCENES:-20}
STAGE1_STEPS=${STAGE1_STEPS:-8000}
STAGE1_LR=${STAGE1_LR:-3e-4}
STAGE1_RESUME_STEPS=${STAGE1_RESUME_STEPS:-12000}
STAGE1B_STEPS=${STAGE1B_STEPS:-6000}
STAGE1B_RESUME_STEPS=${STAGE1B_RESUME_STEPS:-"10000 16000"}
STAGE1B_LR=${STAGE1B_LR:-2e-4}
DN_QUERIES=${DN_QUERIES:-100}
AUX_WEIGHT=${AUX_WEIGHT:-1.0}
LMM_STEPS=${LMM_STEPS:-1500}
STAGE3_STEPS=${STAGE3_STEPS:-1200}
TRACK_DROP=${TRACK_DROP:-0.5}
STAGE3_LR=${STAGE3_LR:-1e-4}
SEEDS=${SEEDS:-"0 1"}
GRID=${GRID:-"0.45/0.4 0.4/0.35 0.35/0.3"}  # birth/keep pairs
NMS_GRID=${NMS_GRID:-"0 2 3 4 5 6"}  # duplicate-suppression radii (metres) tried with each pair
SCALE_GRID=${SCALE_GRID:-"0 40 80 160"}  # score_range_scale (metres) tried at the chosen birth/keep/radius
THREADS=${THREADS:-$(nproc)}
STARTRACK=${STARTRACK:-startrack}
PYTHON=${PYTHON:-python3}
HERE=$(cd "$(dirname "$0")" && pwd)

mkdir -p "$WORK"
synth() {  # synth DIR SEED N
  [ -d "$WORK/$1" ] || { $STARTRACK synth --out "$WORK/$1.partial" --scenes "$3" --frames "$FRAMES" --seed "$2" \
    --force && mv "$WORK/$1.partial" "$WORK/$1"; }
}
synth train11 11 "$SCENES_PER_SEED"
synth train12 12 "$SCENES_PER_SEED"
synth val 3000 "$VAL_SCENES"
synth heldout 2000 "$HELDOUT_SCENES"
if [ ! -d "$WORK/train" ]; then  # one folder of scene directories (links), as --data expects
  mkdir -p "$WORK/train.partial"
  for d in "$WORK"/train11/*/ "$WORK"/train12/*/; do ln -s "$(cd "$d" && pwd)" "$WORK/train.partial/$(basename "$d")"; done
  mv "$WORK/train.partial" "$WORK/train"
fi
if [ ! -d "$WORK/lmm_data" ]; then  # LMM pretraining tracks 20 of the training scenes
  mkdir -p "$WORK/lmm_data.partial"
  for d in $(ls -d "$WORK"/train/*/ | head -n "$LMM_SCENES"); do ln -s "$(cd "$d" && pwd -P)" "$WORK/lmm_data.partial/$(basename "$d")"; done
  mv "$WORK/lmm_data.partial" "$WORK/lmm_data"
fi

# train_stage OUT STEPS ARGS...: start the stage, or resume it when OUT exists (a finished stage returns at once).
step_of() {  # the step a checkpoint written by startrack train has reached
  $PYTHON -c "import sys, torch; print(torch.load(sys.argv[1], map_location='cpu', weights_only=True, mmap=True)['meta']['step'])" "$1"
}
train_stage() {
  local out=$1 steps=$2
  shift 2
  if [ -f "$out" ] && [ "$(step_of "$out")" -ge "$steps" ]; then
    return 0  # done (stage 1 is later resumed past its first schedule)
  elif [ -f "$out" ]; then
    $STARTRACK train --data "$WORK/train" --out "$out" --resume --steps "$steps" --threads "$THREADS"
  else
    $STARTRACK train --data "$WORK/train" --out "$out" --steps "$steps" --threads "$THREADS" "$@"
  fi
}

train_stage "$WORK/stage1.pt" "$STAGE1_STEPS" --config tiny --clip-len 1 --lr "$STAGE1_LR" \
  --aux-weight "$AUX_WEIGHT" --snapshot-every 2000 --save-every 250
[ "$STAGE1_RESUME_STEPS" -gt "$STAGE1_STEPS" ] && train_stage "$WORK/stage1.pt" "$STAGE1_RESUME_STEPS"
train_stage "$WORK/stage1b.pt" "$STAGE1B_STEPS" --init "$WORK/stage1.pt" --clip-len 1 --lr "$STAGE1B_LR" \
  --aux-weight "$AUX_WEIGHT" --dn-queries "$DN_QUERIES" --snapshot-every 2000 --save-every 250
for steps in $STAGE1B_RESUME_STEPS; do
  if [ "$steps" -gt "$STAGE1B_STEPS" ]; then train_stage "$WORK/stage1b.pt" "$steps"; fi
done
S1="$WORK/stage1b.pt"

# Tracker settings: a grid on the validation split, best AMOTA wins (ties: the higher birth, then the smaller
# radius). grid CKPT OUT, then pick OUT: once on stage 1b (its birth/keep collect the LMM pretraining pairs), and
# again on the final model, whose choice is what ships (a later session found that stage 3 changes the best radius).
grid_args=()
for pair in $GRID; do for r in $NMS_GRID; do grid_args+=(--thresholds "$pair/$r"); done; done
grid() {
  [ -f "$2" ] || $PYTHON "$HERE/score_checkpoints.py" --scenes "$WORK/val" --out "$2" --threads "$THREADS" \
    "${grid_args[@]}" "$1"
}
pick() {
  $PYTHON - "$1" <<'EOF'
import json, sys
rows = [r for r in json.load(open(sys.argv[1])) if r["amota"] is not None]
best = (max(rows, key=lambda r: (r["amota"], r["birth"], -r.get("nms_radius", 0.0))) if rows
        else {"birth": 0.4, "keep": 0.35})
print(best["birth"], best["keep"], best.get("nms_radius", 0.0))
EOF
}
grid "$S1" "$WORK/val_grid.json"
read -r BIRTH KEEP NMS < <(pick "$WORK/val_grid.json")
echo "stage-1b settings chosen on the validation split: birth $BIRTH keep $KEEP nms_radius $NMS"

[ -f "$WORK/stage2_lmm.pt" ] || $STARTRACK train --pretrain-lmm --init "$S1" --data "$WORK/lmm_data" \
  --out "$WORK/stage2_lmm.pt" --steps "$LMM_STEPS" --lr 1e-3 --threads "$THREADS" --birth "$BIRTH" --keep "$KEEP"

s=$STAGE3_STEPS  # each stage-3 run also keeps a model-only copy NAME.step$s.pt of its end
for seed in $SEEDS; do
  stage3=(--lr "$STAGE3_LR" --track-drop "$TRACK_DROP" --seed "$seed" --freeze backbone
          --feature-cache "$WORK/feature_cache" --snapshot-every "$s")  # the same for the three arms
  train_stage "$WORK/startrack_s$seed.pt" "$s" --init "$WORK/stage2_lmm.pt" "${stage3[@]}"
  train_stage "$WORK/no_lmm_s$seed.pt" "$s" --init "$S1" "${stage3[@]}" --freeze lmm
  train_stage "$WORK/no_embedding_s$seed.pt" "$s" --init "$WORK/stage2_lmm.pt" "${stage3[@]}" --freeze track_embedding
done

first_seed=${SEEDS%% *}
grid "$WORK/startrack_s$first_seed.step$s.pt" "$WORK/val_grid_final.json"
read -r BIRTH KEEP NMS < <(pick "$WORK/val_grid_final.json")
# The score's decay with range changes no tracker decision, only the written scores, so it is chosen last, at
# the settings above (ties go to the smaller scale; 0, the plain score, is tried first).
scale_args=()
for sc in $SCALE_GRID; do scale_args+=(--thresholds "$BIRTH/$KEEP/$NMS/$sc"); done
[ -f "$WORK/val_grid_scale.json" ] || $PYTHON "$HERE/score_checkpoints.py" --scenes "$WORK/val" \
  --out "$WORK/val_grid_scale.json" --threads "$THREADS" "${scale_args[@]}" "$WORK/startrack_s$first_seed.step$s.pt"
SCALE=$($PYTHON - "$WORK/val_grid_scale.json" <<'EOF2'
import json, sys
rows = [r for r in json.load(open(sys.argv[1])) if r["amota"] is not None]
print(max(rows, key=lambda r: (r["amota"], -r["score_range_scale"]))["score_range_scale"] if rows else 0.0)
EOF2
)
echo "shipped settings chosen on the validation split: birth $BIRTH keep $KEEP nms_radius $NMS score_range_scale $SCALE"

# The held-out split, once, at the chosen settings and at MUTR3D's (the same setting twice when they agree).
if [ ! -f "$WORK/heldout.json" ]; then
  $PYTHON "$HERE/score_checkpoints.py" --scenes "$WORK/heldout" --out "$WORK/heldout.json.partial" \
    --threads "$THREADS" --thresholds "$BIRTH/$KEEP/$NMS/$SCALE" --thresholds 0.4/0.35 \
    "$WORK"/startrack_s*.step"$s".pt "$WORK"/no_lmm_s*.step"$s".pt "$WORK"/no_embedding_s*.step"$s".pt
  mv "$WORK/heldout.json.partial" "$WORK/heldout.json"
fi

cp "$WORK/startrack_s$first_seed.step$s.pt" "$WORK/tiny.pt"
$STARTRACK export --ckpt "$WORK/tiny.pt" --out "$WORK/tiny" --birth "$BIRTH" --keep "$KEEP" --nms-radius "$NMS" \
  --score-range-scale "$SCALE" --force
echo "done: $WORK/tiny.pt and $WORK/tiny (copy both to artifacts/ to ship); held-out scores in $WORK/heldout.json"
