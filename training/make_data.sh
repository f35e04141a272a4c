#!/usr/bin/env bash
# Renders the flights the refinement model is trained, validated and tested on, and
# exports the training/validation ones with `terrainmesh dataset export-training` (the
# same Rust code the workers run makes the network inputs). Idempotent: finished flights
# and exports are kept.
#
# Split by area, never by frame:
#   Autzen (358 x 171 m; its east end has little LiDAR): camera centres in x > 48 % train,
#     x < 20 % test (100 m apart, one 100 m footprint: no test frame sees ground a
#     training frame saw).
#   France (350 x 370 m): x < 45 % train, x > 75 % test (105 m apart).
#   Procedural: scenes 11, 12, 13 train, scene 21 validates, scene 3 tests.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${TERRAINMESH_DATA:-../shared/data}
OUT=${TRAINING_DATA:-training/data}
TM=target/release/terrainmesh
cargo build --release --bin terrainmesh
AUTZEN=(--las "$DATA/autzen/autzen_trim.laz" --ortho "$DATA/autzen/autzen.jpg")
FRANCE=(--las "$DATA/lidar-fr/las_with_several_extra_byte_bloc.laz")

render() {
  local name=$1; shift
  if [ ! -f "$OUT/flights/$name/poses.txt" ]; then
    "$TM" dataset render --out "$OUT/flights/$name" "$@"
  fi
}
export_split() {
  local split=$1 name=$2
  if [ ! -f "$OUT/$split/$name/meta.json" ]; then
    "$TM" dataset export-training --dataset "$OUT/flights/$name" --out "$OUT/$split/$name" --points 1000
  fi
}

if [ -f "$DATA/autzen/autzen_trim.laz" ]; then
  render autzen-train-slam "${AUTZEN[@]}" --region 0.48,0,1,1 --frames 150 --noise slam --seed 101
  render autzen-train-none "${AUTZEN[@]}" --region 0.48,0,1,1 --frames 100 --noise none --seed 102 --heading-deg 90
  render autzen-test-slam "${AUTZEN[@]}" --region 0,0,0.2,1 --frames 40 --noise slam --seed 103
  render autzen-test-none "${AUTZEN[@]}" --region 0,0,0.2,1 --frames 40 --noise none --seed 104
  export_split train autzen-train-slam
  export_split train autzen-train-none
else
  echo "no Autzen data under $DATA: training without it" >&2
fi
if [ -f "$DATA/lidar-fr/las_with_several_extra_byte_bloc.laz" ]; then
  render france-train-slam "${FRANCE[@]}" --region 0,0,0.45,1 --frames 150 --noise slam --seed 201
  render france-train-none "${FRANCE[@]}" --region 0,0,0.45,1 --frames 100 --noise none --seed 202 --heading-deg 90
  render france-test-slam "${FRANCE[@]}" --region 0.75,0,1,1 --frames 40 --noise slam --seed 203
  render france-test-none "${FRANCE[@]}" --region 0.75,0,1,1 --frames 40 --noise none --seed 204
  export_split train france-train-slam
  export_split train france-train-none
else
  echo "no France data under $DATA: training without it" >&2
fi
for s in 11 12 13; do
  render "procedural-$s-slam" --seed "$s" --frames 80 --noise slam
  render "procedural-$s-none" --seed "$s" --frames 40 --noise none --heading-deg 90
  export_split train "procedural-$s-slam"
  export_split train "procedural-$s-none"
done
render procedural-21-slam --seed 21 --frames 40 --noise slam
export_split val procedural-21-slam
render procedural-3-slam --seed 3 --frames 60 --noise slam
render procedural-3-none --seed 3 --frames 60 --noise none
echo "training data ready under $OUT"
