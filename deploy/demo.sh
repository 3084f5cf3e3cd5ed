#!/bin/sh
# `make demo`: train (or reuse) a bundle on both shared CMU folders (cmu/ and
# cmu-more/) with six trials of cmu/ held back, start `motiond serve`, replay
# the held-back trials as six live streams in real time, and print the
# predictions as they arrive.
#
# Usage: deploy/demo.sh BIN_DIR DATA_DIR WORK_DIR
set -eu
BIN=$1
DATA=$2
WORK=$3
CMU="$DATA/cmu"
MORE="$DATA/cmu-more"
for d in "$CMU" "$MORE"; do
  if [ ! -f "$d/INDEX.tsv" ]; then
    echo "demo: no CMU data at $d (INDEX.tsv missing); put cmu/ and cmu-more/ in ../shared/data" >&2
    echo "      or point MOTIOND_DATA at the folder that holds them: make demo MOTIOND_DATA=DIR" >&2
    exit 2
  fi
done
HELD="05/05_01.amc 127/127_06.amc 16/16_07.amc 64/64_07.amc 135/135_09.amc 14/14_32.amc"
mkdir -p "$WORK"

# The training tables: both INDEX.tsv without the held-back trials and without box.
held_re=$(echo "$HELD" | sed 's/ /|/g')
awk -F'\t' -v held="^($held_re)\$" 'NR == 1 || ($1 !~ held && $3 != "box")' \
  "$CMU/INDEX.tsv" > "$WORK/train.tsv"
awk -F'\t' 'NR == 1 || $3 != "box"' "$MORE/INDEX.tsv" > "$WORK/train-more.tsv"

if [ ! -f "$WORK/bundle/manifest.json" ]; then
  trials=$(awk -F'\t' 'NR > 1 && $3 != "skeleton"' "$WORK/train.tsv" "$WORK/train-more.tsv" | wc -l)
  echo "== training on $trials trials of cmu/ and cmu-more/ (6-12 minutes on 2 cores)"
  "$BIN/motiond" train --data "$CMU" --labels "$WORK/train.tsv" \
    --data "$MORE" --labels "$WORK/train-more.tsv" --out "$WORK/bundle" \
    --jobs 2 --name cmu-demo --overwrite
else
  echo "== reusing $WORK/bundle (delete it to retrain)"
  "$BIN/motiond" inspect "$WORK/bundle" | head -n 8
fi

INGEST=tcp://127.0.0.1:15555
PUBLISH=tcp://127.0.0.1:15556
"$BIN/motiond" serve --model "$WORK/bundle" --ingest-bind "$INGEST" --publish-bind "$PUBLISH" \
  --http-bind 127.0.0.1:0 --log-format text --publish-mode change &
SERVE=$!
trap 'kill $SERVE 2>/dev/null || true' EXIT
trap 'kill $SERVE 2>/dev/null; exit 130' INT TERM
sleep 3

files=""
for f in $HELD; do files="$files $CMU/$f"; done
echo "== replaying the held-back trials as live streams held-0..held-5 (true classes: walk run jump golf karate sit);"
echo "   the daemon publishes a stream's label when it changes (the bundle's label rule), with its onset (since)"
"$BIN/motiond" watch --from "$PUBLISH" --timeout 40 &
WATCH=$!
sleep 1
# shellcheck disable=SC2086
"$BIN/motiond" replay $files --to "$INGEST" --streams 6 --rate realtime --stream-prefix held-
sleep 2
kill $WATCH 2>/dev/null || true
wait $WATCH 2>/dev/null || true
kill -TERM $SERVE
wait $SERVE || true
trap - EXIT INT TERM
