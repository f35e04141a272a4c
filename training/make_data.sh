#!/usr/bin/env bash
# Renders the flights the refinement model is trained, validated and tested on, and
# exports the training/validation ones with `terrainmesh dataset export-training` (the
# same Rust code the workers run makes the network inputs). Idempotent: finished flights
# and exports are kept.
#
# Training distribution (as wide as real flights): random independent poses
# (`dataset render --random-poses`): altitude 25-200 m log-uniform, tilt 0-25 degrees,
# any heading; focal lengths 512 / 400 / 300 px on 512 px images (fields of view 53, 65
# and 81 degrees, like common drone cameras); noise none, SLAM and SfM-like at scales
# 0.5 / 1 / 2; 250-4000 points (two counts per flight); samples alternate with and
# without keypoint sigmas (`export-training --sigma alternate`).
#
# Split by area, never by frame (camera centres; footprints reach half a footprint
# further, so a 150 m test frame can see ground near the training area's edge):
#   Autzen (358 x 171 m): x > 48 % train, x < 20 % test.
#   France (350 x 370 m): x < 45 % train, x > 75 % test.
#   Delft (both AHN3 tiles, 264 x 228 m, class-textured): x < 45 % train, x > 75 % test.
#   Sevilla catedral (300 x 300 m, class-textured): y < 45 % train, y > 75 % test;
#     Sevilla PlazaNueva (another part of the city) validates.
#   Procedural: scenes 11-14 train, 21 validates, 3 tests.
# Test flights (lanes at fixed altitudes and tilts) are rendered here too and
# evaluated by eval_tables.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${TERRAINMESH_DATA:-../shared/data}
OUT=${TRAINING_DATA:-training/data}
FRAMES=${TRAIN_FRAMES:-30}
TEST_FRAMES=${TEST_FRAMES:-6}
# Side of the exported network input (the committed model's: 256). Exports of another
# size go to their own folder, e.g. INPUT_SIZE=224 TRAINING_EXPORTS=training/data224 (the
# flights stay under $OUT/flights); an export of another size than INPUT_SIZE is redone.
INPUT_SIZE=${INPUT_SIZE:-256}
EXPORTS=${TRAINING_EXPORTS:-$OUT}
# The initialization the exported meshes come from (export-training --init): `paper` (the
# committed v3 model's) or `triangulation` (init_tri, the v5 model's), each in its own
# folder: INIT=triangulation TRAINING_EXPORTS=training/data-tri. An export made with
# another init than INIT is redone.
INIT=${INIT:-paper}
current_export() {
  # The export at $1 exists with this input size and init (exports without an init key
  # were made with the paper's).
  local meta=$1/meta.json
  [ -f "$meta" ] && grep -q "\"input_size\": $INPUT_SIZE," "$meta" || return 1
  if grep -q '"init":' "$meta"; then grep -q "\"init\": \"$INIT\"" "$meta"; else [ "$INIT" = paper ]; fi
}
# TEST_FLIGHTS=0 renders only what training needs (train/ and val/); the test and harm
# lanes can follow in a second run while the training runs.
TEST_FLIGHTS=${TEST_FLIGHTS:-1}
TM=target/release/terrainmesh
cargo build --release --bin terrainmesh

# Class labels: Autzen's LiDAR leaves trees and buildings unclassified (class 1) and
# Brighton's photogrammetric cloud has no classes at all; both get classes derived by
# the rules of `terrainmesh_dataset::derived_classes` (`--classes fill`: ground filter,
# height above ground and colour; checked against the classified tiles with
# `terrainmesh dataset check-classes`, training/README.md). The images are the same as
# without (their colours are real); only Semantics_5 changes. Autzen's grey paths are not
# roads (`"roads": false`); Brighton's asphalt loop is.
AUTZEN=(--las "$DATA/autzen/autzen_trim.laz" --ortho "$DATA/autzen/autzen.jpg" --classes fill
  --class-rules-json '{"roads": false}')
FRANCE=(--las "$DATA/lidar-fr/las_with_several_extra_byte_bloc.laz")
DELFT=(--las "$DATA/delft/ahn3_cropped_1.laz,$DATA/delft/ahn3_cropped_2.laz")
SEVILLA=(--las "$DATA/sevilla/catedral.laz")
PLAZA=(--las "$DATA/sevilla/PlazaNueva.laz")

render() {
  local name=$1; shift
  if [ ! -f "$OUT/flights/$name/poses.txt" ]; then
    "$TM" dataset render --out "$OUT/flights/$name" "$@" > /dev/null
    echo "rendered $name"
  fi
}
export_split() {
  local split=$1 name=$2 points=$3
  # An export of another input size or init is made again.
  if ! current_export "$EXPORTS/$split/$name"; then
    rm -rf "$EXPORTS/$split/$name"
    "$TM" dataset export-training --dataset "$OUT/flights/$name" --out "$EXPORTS/$split/$name" \
      --points "$points" --sigma alternate --input-size "$INPUT_SIZE" --init "$INIT" > /dev/null
    echo "exported $split/$name"
  fi
}

FOCALS=(512 400 300)
SCALES=(0.5 1 2)
COUNTS=(250 500 1000 2000 4000)
flight_index=0
# One training (or validation) area: three flights (noise none, slam, sfm), random poses.
train_area() {
  local split=$1 name=$2 region=$3 seed=$4; shift 4
  local noise
  for noise in none slam sfm; do
    local i=$flight_index
    flight_index=$((flight_index + 1))
    local focal=${FOCALS[$((i % 3))]} scale=${SCALES[$(((i / 3) % 3))]}
    local c1=${COUNTS[$((i % 5))]} c2=${COUNTS[$(((i + 2) % 5))]}
    local f="$name-$noise"
    render "$f" "$@" --region "$region" --random-poses --altitude-range-m 25,200 \
      --pitch-range-deg 0,25 --frames "$FRAMES" --noise "$noise" --noise-scale "$scale" \
      --focal "$focal" --points "$c1,$c2" --seed "$((seed + i))"
    export_split "$split" "$f" "$c1,$c2"
  done
}

# Test flights: lanes at 35, 70, 100, 150 m, nadir and 15 degrees, noise none/slam/sfm,
# 1000 points, focal 512; and the same lanes with 250 and 4000 points (`sweep-*`).
test_area() {
  [ "$TEST_FLIGHTS" = 1 ] || return 0
  local name=$1 region=$2 seed=$3; shift 3
  local alt pitch noise
  for alt in 35 70 100 150; do
    for pitch in 0 15; do
      for noise in none slam sfm; do
        render "test-$name-a$alt-p$pitch-$noise" "$@" --region "$region" --altitude-m "$alt" \
          --pitch-deg "$pitch" --heading-deg 45 --frames "$TEST_FRAMES" --noise "$noise" \
          --points 1000 --seed "$((seed + alt + pitch))"
        # The same lane (same seed: same poses and images) with 250 and 4000 points, for
        # the point-count sweep (`POINTS=250|4000 bash training/eval_tables.sh`).
        render "sweep-$name-a$alt-p$pitch-$noise" "$@" --region "$region" --altitude-m "$alt" \
          --pitch-deg "$pitch" --heading-deg 45 --frames "$TEST_FRAMES" --noise "$noise" \
          --points 250,4000 --seed "$((seed + alt + pitch))"
      done
    done
  done
}

# Harm lanes (calibrate_guard.py only, never trained on: no export): noiseless lanes at
# the low altitudes where exact keypoints make the init best, 35 and 70 m, nadir and 15
# degrees, 1000 points, over the training region. The random-pose noiseless training
# flights average over 25-200 m, so a loss at 35 m hides in their flight mean.
harm_area() {
  [ "$TEST_FLIGHTS" = 1 ] || return 0
  local name=$1 region=$2 seed=$3; shift 3
  local alt pitch
  for alt in 35 70; do
    for pitch in 0 15; do
      render "harm-$name-a$alt-p$pitch-none" "$@" --region "$region" --altitude-m "$alt" \
        --pitch-deg "$pitch" --heading-deg 45 --frames "$TEST_FRAMES" --noise none \
        --points 1000 --seed "$((seed + alt + pitch))"
    done
  done
}

have() { [ -f "$1" ] || { echo "no $1: training without it" >&2; return 1; }; }

if have "$DATA/autzen/autzen_trim.laz"; then
  train_area train autzen 0.48,0,1,1 1000 "${AUTZEN[@]}"
  test_area autzen 0,0,0.2,1 1100 "${AUTZEN[@]}"
  harm_area autzen 0.48,0,1,1 1200 "${AUTZEN[@]}"
fi
if have "$DATA/lidar-fr/las_with_several_extra_byte_bloc.laz"; then
  train_area train france 0,0,0.45,1 2000 "${FRANCE[@]}"
  test_area france 0.75,0,1,1 2100 "${FRANCE[@]}"
  harm_area france 0,0,0.45,1 2200 "${FRANCE[@]}"
fi
if have "$DATA/delft/ahn3_cropped_1.laz"; then
  train_area train delft 0,0,0.45,1 3000 "${DELFT[@]}"
  test_area delft 0.75,0,1,1 3100 "${DELFT[@]}"
  harm_area delft 0,0,0.45,1 3200 "${DELFT[@]}"
fi
if have "$DATA/sevilla/catedral.laz"; then
  train_area train sevilla 0,0,1,0.45 4000 "${SEVILLA[@]}"
  test_area sevilla 0,0.75,1,1 4100 "${SEVILLA[@]}"
  harm_area sevilla 0,0,1,0.45 4200 "${SEVILLA[@]}"
fi
if have "$DATA/sevilla/PlazaNueva.laz"; then
  train_area val plazanueva 0,0,1,1 4500 "${PLAZA[@]}"
fi
for s in 11 12 13 14; do
  train_area train "procedural-$s" 0,0,1,1 "$((5000 + 100 * s))" --scene-seed "$s"
done
train_area val procedural-21 0,0,1,1 7100 --scene-seed 21
test_area procedural-3 0,0,1,1 7300 --scene-seed 3

# EXTRA_TRAINING=1: the real-texture and camera-variety additions below, exported to
# $EXPORTS/train-extra (train.py --extra-train). The committed model v3 trained on train/
# alone, so the default run still reproduces it.
if [ "${EXTRA_TRAINING:-0}" = 1 ]; then
# Camera variety real surveys have: oblique views (tilt 25-45 degrees) and fields of
# view from 45 to 90 degrees (focal 618 and 256 px on 512 px images, beside 400), over
# the same training regions: one flight per noise model and area.
OBLIQUE_FOCALS=(618 256 400)
oblique_area() {
  local name=$1 region=$2 seed=$3; shift 3
  local noise j=0
  for noise in none slam sfm; do
    local focal=${OBLIQUE_FOCALS[$((j % 3))]} c1=${COUNTS[$((j + 1))]}
    local f="oblique-$name-$noise"
    render "$f" "$@" --region "$region" --random-poses --altitude-range-m 25,150 \
      --pitch-range-deg 25,45 --frames "$((FRAMES / 2))" --noise "$noise" \
      --focal "$focal" --points "$c1" --seed "$((seed + j))"
    export_split train-extra "$f" "$c1"
    j=$((j + 1))
  done
}
[ -f "$DATA/autzen/autzen_trim.laz" ] && oblique_area autzen 0.48,0,1,1 1300 "${AUTZEN[@]}"
[ -f "$DATA/lidar-fr/las_with_several_extra_byte_bloc.laz" ] && oblique_area france 0,0,0.45,1 2300 "${FRANCE[@]}"
[ -f "$DATA/delft/ahn3_cropped_1.laz" ] && oblique_area delft 0,0,0.45,1 3300 "${DELFT[@]}"
[ -f "$DATA/sevilla/catedral.laz" ] && oblique_area sevilla 0,0,1,0.45 4300 "${SEVILLA[@]}"
oblique_area procedural-12 0,0,1,1 5300 --scene-seed 12

# Brighton (Minnesota): the photogrammetric RGB cloud of a real drone flight, rendered
# with its real colours at the altitudes its photos were taken from (the cloud is 106 x
# 98 m). Camera centres in the north-east quarter only: the south-west photos
# (DJI_0027-0031) are the real-photo validation of brighton_photos.py.
BRIGHTON=(--las "$DATA/brighton/model.laz" --classes fill)
if have "$DATA/brighton/model.laz"; then
  j=0
  for noise in none slam sfm; do
    f="brighton-$noise"
    render "$f" "${BRIGHTON[@]}" --region 0.5,0.5,1,1 --random-poses --altitude-range-m 20,60 \
      --pitch-range-deg 0,45 --frames "$FRAMES" --noise "$noise" --focal "${FOCALS[$j]}" \
      --points 1000 --seed "$((8000 + j))"
    export_split train-extra "$f" 1000
    # The south-west quarter (never trained on) validates the segmenter on real colours
    # (train_segmenter.py --extra-val).
    render "brighton-val-$noise" "${BRIGHTON[@]}" --region 0,0,0.5,0.5 --random-poses \
      --altitude-range-m 20,60 --pitch-range-deg 0,45 --frames "$((FRAMES / 3))" \
      --noise "$noise" --focal "${FOCALS[$j]}" --points 1000 --seed "$((8100 + j))"
    export_split val-extra "brighton-val-$noise" 1000
    j=$((j + 1))
  done
  # Real photo -> depth pairs (poses refined against the cloud); the north-east photos
  # train, the south-west ones validate (eval only, see training/README.md).
  # Their label images (Semantics_5) are rendered from the cloud's derived classes.
  if [ ! -f "$OUT/brighton-classes.npy" ]; then
    "$TM" dataset check-classes --las "$DATA/brighton/model.laz" --classes fill \
      --out-npy "$OUT/brighton-classes.npy" > /dev/null
  fi
  if [ ! -f "$OUT/brighton-photos/report.json" ] || [ ! -d "$OUT/brighton-photos/train-none/Semantics_5" ]; then
    training/.venv/bin/python training/brighton_photos.py --out "$OUT/brighton-photos" \
      --classes "$OUT/brighton-classes.npy"
  fi
  # split:noise:export folder (the validation photos validate the segmenter only).
  for job in train:none:train-extra train:real:train-extra val:none:val-extra; do
    IFS=: read -r split noise dest <<< "$job"
    name="brighton-photos-$noise"
    [ "$split" = val ] && name="brighton-photos-val-$noise"
    if ! current_export "$EXPORTS/$dest/$name"; then
      rm -rf "${EXPORTS:?}/$dest/$name"
      "$TM" dataset export-training --dataset "$OUT/brighton-photos/$split-$noise" \
        --out "$EXPORTS/$dest/$name" --points 1000 --sigma none \
        --input-size "$INPUT_SIZE" --init "$INIT" > /dev/null
      echo "exported $dest/$name"
    fi
  done
fi
fi
echo "training data ready under $OUT"
