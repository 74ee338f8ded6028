#!/usr/bin/env bash
# Regenerate the detection figures in docs/detection.md for the shipped models: the real valid split
# (raw and label-corrected precision), a held-out simulator set with the new views (seed 901, never
# used for training), int8 against fp32 where an fp32 file is given, and the speed benchmarks.
# Usage: bash scripts/eval_models.sh [OUT.md] [FP32_DETECTOR.onnx]   (after setup; ~10 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-docs/detection.md}
fp32=${2:-}
bin=.venv/bin/ys3am-edge
det=models/ys3am-lite0-320-int8.onnx
seg=models/ys3am-seg5-lite0-64-int8.onnx
tmp=$(mktemp -d)
$bin sim render --count 150 --seed 901 --out "$tmp/simval" --workers 2 >/dev/null 2>&1
real=../shared/datasets/asparagus-rgb/valid
corr=docs/label-corrections/asparagus-rgb-valid.json
{
  echo "# Detection and segmentation figures"
  echo
  echo "Produced by \`bash scripts/eval_models.sh\` on $(date -u +%Y-%m-%d) ($(nproc) cores)."
  echo "Held-out simulator set: \`ys3am-edge sim render --count 150 --seed 901\` (40 % low views; training used seeds 100, 200 and 300)."
  echo "Real set: \`$real\` (labels incomplete in clusters: raw precision is a lower bound; the label-corrected"
  echo "precision counts the false positives judged unlabelled spears in \`$corr\`)."
  echo "Confidence: the detector card's operating threshold unless a line says otherwise."
  echo
  for data in "$real" "$tmp/simval/yolo"; do
    name=$(basename "$(dirname "$data")")/$(basename "$data")
    models=("$det"); [ -n "$fp32" ] && models+=("$fp32")
    for m in "${models[@]}"; do
      echo "## $name, $(basename "$m")"
      echo
      echo '```'
      extra=(); [ "$data" = "$real" ] && [ -e "$corr" ] && extra=(--corrections "$corr")
      $bin eval detect --data "$data" --model "$m" --segmenter "$seg" "${extra[@]}" 2>/dev/null
      echo '```'
      echo
    done
  done
  echo "## Speed (2 threads)"
  echo
  echo '```'
  if [ -n "$fp32" ]; then $bin bench detect --model "$fp32" --model "$det" --ops 2>/dev/null
  else $bin bench detect --model "$det" --ops 2>/dev/null; fi
  $bin bench segment --model models/ys3am-seg5-lite0-64-fp32.onnx --model "$seg" 2>/dev/null
  echo '```'
} > "$out"
rm -rf "$tmp"
echo "wrote $out"
