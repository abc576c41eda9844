#!/usr/bin/env bash
# A room on a relay on loopback: `tools/room_call.sh OUT CLIP:WAV:NAME[:IMPAIR] ...` starts a relay
# (or two clustered, with CLUSTER=1: participants alternate between them), makes the room
# with the first participant and joins the others to it, each sending its clip and speech
# and recording the others under OUT/<participant>/. Extra `facecall call` flags come from
# $ARGS (default: --loop --frames 150 --speed 0.5 --cpu --kbps 8). Each participant's final
# JSON line is OUT/<name>.json. IMPAIR is that participant's --impair on its path to the
# relay (e.g. `way=down,rate=20kbit`: a slow subscriber).
set -euo pipefail
F=${FACECALL:-target/release/facecall}
OUT=$1; shift
ARGS=${ARGS:---loop --frames 150 --speed 0.5 --cpu --kbps 8}
mkdir -p "$OUT"
"$F" relay --bind 127.0.0.1:0 > "$OUT/relay1.out" 2> "$OUT/relay1.err" &
PIDS=($!)
trap 'kill ${PIDS[@]} 2>/dev/null || true' EXIT
wait_line() { for _ in $(seq 100); do [ -s "$1" ] && head -1 "$1" | grep -q "$2" && return 0; sleep 0.1; done; echo "no $2 in $1" >&2; exit 1; }
wait_line "$OUT/relay1.out" relay
R1=$(head -1 "$OUT/relay1.out" | python3 -c 'import json,sys; print(json.load(sys.stdin)["relay"])')
RELAYS=("$R1")
if [ "${CLUSTER:-0}" = 1 ]; then
  "$F" relay --bind 127.0.0.1:0 --cluster-root "$R1" > "$OUT/relay2.out" 2> "$OUT/relay2.err" &
  PIDS+=($!)
  wait_line "$OUT/relay2.out" relay
  RELAYS+=("$(head -1 "$OUT/relay2.out" | python3 -c 'import json,sys; print(json.load(sys.stdin)["relay"])')")
fi
CODE=
i=0
CALLS=()
for p in "$@"; do
  IFS=: read -r clip wav name impair <<< "$p"
  imp=()
  [ -n "${impair:-}" ] && imp=(--impair "$impair")
  relay=${RELAYS[$((i % ${#RELAYS[@]}))]}
  if [ -z "$CODE" ]; then
    "$F" call --relay "$relay" --create --headless --input "$clip" --audio-input "$wav" --name "$name" "${imp[@]}" \
      --record-dir "$OUT/$name" $ARGS > "$OUT/$name.out" 2> "$OUT/$name.err" &
    CALLS+=($!)
    wait_line "$OUT/$name.out" room
    CODE=$(head -1 "$OUT/$name.out" | python3 -c 'import json,sys; print(json.load(sys.stdin)["room"])')
  else
    "$F" call --relay "$relay" --join "$CODE" --headless --input "$clip" --audio-input "$wav" --name "$name" "${imp[@]}" \
      --record-dir "$OUT/$name" $ARGS > "$OUT/$name.out" 2> "$OUT/$name.err" &
    CALLS+=($!)
  fi
  echo "$name -> $relay $clip" >&2
  i=$((i + 1))
  sleep "${STAGGER:-0}"
done
rc=0
for c in "${CALLS[@]}"; do wait "$c" || rc=$?; done
for p in "$@"; do
  IFS=: read -r clip wav name _ <<< "$p"
  tail -1 "$OUT/$name.out" > "$OUT/$name.json"
done
exit $rc
