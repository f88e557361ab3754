#!/usr/bin/env bash
# Peak resident memory and wall time (GNU time) of the image encoder's trainer on whole
# five-cube CubeDrop episodes (479 frames, built-in 64x64 tokens, patch supervision, the quick
# preset, batch 32), for any wksp binary and episode count; the trainer's log (DIR/log) has the
# time at each step:
#   bash bench/encoder_memory.sh target/debug/wksp DIR [EPISODES [STEPS [BATCH]]]
# The demos are made once per DIR (a failed preparation is started over) and reused; the
# trainer's run directory is made anew.
set -euo pipefail
BIN=$1; D=$2; N=${3:-40}; STEPS=${4:-3}; BATCH=${5:-32}
mkdir -p "$D"
if [ ! -f "$D/s$N/meta/info.json" ]; then
    rm -rf "$D/cd$N" "$D/t$N" "$D/l$N" "$D/e$N" "$D/p$N" "$D/s$N"
    "$BIN" collect --task cube-drop --episodes "$N" --seed 1 --workers 2 --out "$D/cd$N" > /dev/null
    "$BIN" tokenize "$D/cd$N" --workers 2 --out "$D/t$N" > /dev/null
    "$BIN" label "$D/t$N" --task cube-drop --out "$D/l$N" > /dev/null
    "$BIN" events "$D/l$N" --task cube-drop --out "$D/e$N" > /dev/null
    "$BIN" point "$D/e$N" --pointer oracle --task cube-drop --out "$D/p$N" > /dev/null
    "$BIN" salient "$D/p$N" --max-size 8 --out "$D/s$N" > /dev/null
fi
rm -rf "$D/enc$N"
/usr/bin/time -f "%M %e" -o "$D/time.txt" "$BIN" train-encoder "$D/s$N" --tokens tokens.global --supervision patch --proprio-dims 10 \
    --preset quick --max-steps "$STEPS" --batch-size "$BATCH" --out "$D/enc$N" > "$D/log" 2>&1 || { tail -5 "$D/log"; exit 1; }
read -r kb seconds < "$D/time.txt"
echo "train-encoder, $N episodes, batch $BATCH, $STEPS steps: $(( kb / 1024 )) MB max RSS, $seconds s wall"
