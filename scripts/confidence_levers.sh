#!/usr/bin/env bash
# The table of docs/results.md "A map that knows where it is wrong": each lever alone and combined.
# Every calibration is fitted on the shared Replica frames 400–590 (positions 0:20) only and scored
# on 600–800 (20:41); frames/s is map-build end to end on the 7-Scenes kitchen's first 100 frames.
# Usage: bash scripts/confidence_levers.sh [OUT [ROW…]]   (after scripts/setup.sh; ROW: only those rows)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/confidence-levers}
ONLY=" ${*:2} "
SHARED=${EVMAP_SHARED_DATA:-../shared/data}
REPLICA=$SHARED/replica-office0-sem
KITCHEN=$SHARED/7scenes-redkitchen-seq01
mkdir -p "$OUT"
B=.venv/bin
row() {  # NAME FUSION AUDITOR SEGMENTER CALIBRATE(yes|no)
  local name=$1 fusion=$2 auditor=$3 seg=$4 cal=$5 d=$OUT/$1
  if [ "$ONLY" != "  " ] && [[ "$ONLY" != *" $name "* ]]; then return; fi
  mkdir -p "$d"
  printf 'mapping:\n  fusion: "%s"\nperception:\n  auditor: "%s"\n  segmenter: "%s"\n' "$fusion" "$auditor" "$seg" > "$d/config.yaml"
  local calib=off
  if [ "$cal" = yes ]; then
    $B/map-train --mode map_calibrate --out "$d/calibration.json" --sequence "$REPLICA" --frames 0:20 \
      --segmenter "$seg" --build-config "$d/config.yaml" > "$d/fit.log" 2>&1
    calib=$d/calibration.json
  fi
  $B/map-eval semantic "$REPLICA" --frames 20:41 --config "$d/config.yaml" --map-calibration "$calib" \
    --out "$d/eval" > "$d/eval.log" 2>&1
  if [ -z "${LEVERS_NO_KITCHEN:-}" ]; then  # LEVERS_NO_KITCHEN=1: the Replica columns only
    $B/map-build "$KITCHEN" --config "$d/config.yaml" --map-calibration "$calib" -n 100 -q --out "$d/kitchen" > "$d/kitchen.log" 2>&1
  fi
  .venv/bin/python - "$name" "$d" <<'PY'
import json, sys
name, d = sys.argv[1], sys.argv[2]
r = json.load(open(f"{d}/eval/results.json")); c = r["confidence"]
if name.startswith("belief"):  # the map's belief as its confidence (what evmap exported before)
    c = r["belief"]; c["fields"]["1-confidence"] = c["fields"]["1-belief"]
import os
k = json.load(open(f"{d}/kitchen/metrics.json")) if os.path.exists(f"{d}/kitchen/metrics.json") else {"frames_per_s": float("nan")}
print(f"| {name} | {r['voxel_miou']:.3f} | {c['accuracy']:.3f} | {c['mean_confidence']:.3f} | {c['ece']:.3f} | "
      f"{c['fields']['1-confidence']['auroc']:.3f} | {c['fields']['1-confidence']['aupr']:.3f} | {c['aurc']:.3f} | {k['frames_per_s']:.1f} |")
PY
}
echo "| lever | voxel mIoU | accuracy | mean confidence | ECE | AUROC (1 − conf. → wrong) | AUPR | AURC | kitchen frames/s |"
echo "|---|---|---|---|---|---|---|---|---|"
row belief-dempster dempster off mosaic no-belief
row uncalibrated-dempster dempster off mosaic no
row uncalibrated-cautious cautious off mosaic no
row calibrated-dempster dempster off mosaic yes
row calibrated-cautious cautious off mosaic yes
row calibrated-dempster-auditor dempster flip mosaic yes
row calibrated-ensemble dempster off mosaic+ade20k yes
