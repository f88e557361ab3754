#!/usr/bin/env bash
# Peak resident memory (GNU time) of the policy trainer at 200 and 1000 steps, and of Wksp
# rollouts on CubeDrop, for any wksp binary: bash bench/peak_rss.sh target/debug/wksp DIR
set -euo pipefail
BIN=$1; D=$2; rm -rf "$D"; mkdir -p "$D"
rss() { /usr/bin/time -f "%M" -o "$D/rss.txt" "$@" > "$D/log" 2>&1 || { cat "$D/log"; exit 1; }; echo "$(( $(cat $D/rss.txt) / 1024 )) MB"; }
$BIN collect --task point-goal --horizon 32 --episodes 200 --seed 1 --out $D/pg > /dev/null
for s in 200 1000; do echo "train-policy vanilla-dp quick, $s steps: $(rss $BIN train-policy $D/pg --method vanilla-dp --preset quick --max-steps $s --out $D/p$s)"; done
$BIN collect --task cube-drop --target 1 --episodes 6 --seed 5 --out $D/cd > /dev/null
$BIN tokenize $D/cd --out $D/t > /dev/null
$BIN label $D/t --task cube-drop --out $D/l > /dev/null
$BIN events $D/l --task cube-drop --max-events 1 --out $D/e > /dev/null
$BIN point $D/e --pointer oracle --task cube-drop --out $D/pt > /dev/null
$BIN salient $D/pt --max-size 4 --out $D/s > /dev/null
$BIN train-encoder $D/s --tokens tokens.global --supervision patch --proprio-dims 10 --preset quick --max-steps 2 --out $D/enc > /dev/null
$BIN encode $D/s --run $D/enc --out $D/w > /dev/null
$BIN train-policy $D/w --method wksp --proprio-dims 10 --preset quick --max-steps 2 --out $D/pw > /dev/null
printf 'target = 1\n' > $D/task.toml
for n in 2 8; do echo "eval wksp cube-drop (1 cube, 64x64), $n episodes: $(rss $BIN eval $D/pw --task cube-drop --task-config $D/task.toml --encoder $D/enc --episodes $n --out $D/ev$n)"; done
grep -o "success [^,]*" $D/log || true
