#!/usr/bin/env bash
# Two headless `facecall call` processes on loopback through the same simulated network, once
# per seed: did they pair, exchange frames, and how did each end (exit code, "ended").
#
#   tools/pair_seeds.sh BIN INPUT IMPAIR "SEEDS" [extra call args...]
#   tools/pair_seeds.sh target/release/facecall s50.fcv loss=0.2,reorder=0.1,jitter=200 "$(seq 1 10)" --loop --frames 150
#
# A listener still waiting 40 s after its caller ended (a caller that never paired) gets Ctrl-C,
# and is killed 10 s later if it ignores it.
set -u
bin=$1 input=$2 impair=$3 seeds=$4
shift 4
summary() {
    python3 -c '
import json, sys
lines = [l for l in open(sys.argv[1]) if l.startswith("{")]
v = json.loads(lines[-1]) if lines else {}
print(v.get("ended"), "| sent", v.get("sent_frames"), "received", v.get("received_frames"),
      "| %.1f s" % v.get("seconds", 0))' "$1"
}
for seed in $seeds; do
    d=$(mktemp -d)
    "$bin" call --listen 127.0.0.1:0 --headless --input "$input" --impair "$impair" --seed "$seed" "$@" \
        >"$d/listener.out" 2>"$d/listener.err" &
    listener=$!
    for _ in $(seq 1 200); do [ -s "$d/listener.out" ] && break; sleep 0.05; done
    peer=$(python3 -c 'import json,sys; v=json.loads(open(sys.argv[1]).readline()); print(v["code"]+"@"+v["listening"])' "$d/listener.out")
    timeout 180 "$bin" call "$peer" --headless --input "$input" --impair "$impair" --seed "$seed" "$@" \
        >"$d/caller.out" 2>"$d/caller.err"
    caller_rc=$?
    timeout 40 tail --pid=$listener -f /dev/null
    kill -INT $listener 2>/dev/null && echo "  (listener still waiting 40 s after its caller: Ctrl-C)"
    timeout 10 tail --pid=$listener -f /dev/null
    kill -9 $listener 2>/dev/null && echo "  (listener ignored Ctrl-C: killed)"
    wait $listener
    listener_rc=$?
    echo "seed $seed: listener exit $listener_rc, caller exit $caller_rc"
    echo "  listener: $(summary "$d/listener.out")"
    echo "  caller:   $(summary "$d/caller.out")"
    rm -rf "$d"
done
