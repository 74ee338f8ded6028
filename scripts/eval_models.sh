#!/usr/bin/env bash
# Regenerate the detection figures in docs/detection.md: a held-out simulator set (fixed seed 900,
# never used for training), the real valid split, fp32 vs int8, and the speed benchmarks.
# Usage: bash scripts/eval_models.sh [OUT.md]   (run after setup; takes a few minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-docs/detection.md}
bin=.venv/bin/ys3am-edge
tmp=$(mktemp -d)
$bin sim render --count 150 --seed 900 --out "$tmp/simval" --workers 0 >/dev/null
real=../shared/datasets/asparagus-rgb/valid
{
  echo "# Detection and segmentation figures"
  echo
  echo "Produced by \`bash scripts/eval_models.sh\` on $(date -u +%Y-%m-%d) ($(nproc) cores)."
  echo "Held-out simulator set: \`ys3am-edge sim render --count 150 --seed 900\` (training used seed 100)."
  echo "Real set: \`$real\` (labels incomplete in clusters: precision there is a lower bound)."
  echo
  for data in "$tmp/simval/yolo" "$real"; do
    for p in fp32 int8; do
      echo "## $(basename "$(dirname "$data")")/$(basename "$data"), $p"
      echo
      echo '```'
      $bin eval detect --data "$data" --model models/ys3am-lite-320-$p.onnx --segmenter models/ys3am-seg-48-$p.onnx 2>/dev/null
      $bin eval detect --data "$data" --model models/ys3am-lite-320-$p.onnx --conf 0.3 2>/dev/null | head -1 | sed 's/^/at conf 0.3: /'
      echo '```'
      echo
    done
  done
  echo "## Speed (2 threads)"
  echo
  echo '```'
  $bin bench detect --model models/ys3am-lite-320-fp32.onnx --model models/ys3am-lite-320-int8.onnx --ops 2>/dev/null
  $bin bench segment --model models/ys3am-seg-48-fp32.onnx --model models/ys3am-seg-48-int8.onnx 2>/dev/null
  echo '```'
} > "$out"
rm -rf "$tmp"
echo "wrote $out"
