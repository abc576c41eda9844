#!/usr/bin/env bash
# The voice bars of a headless pair on loopback: both sides send a clip and a speech file
# (looped), each records what it heard; prints each side's voice figures and the wideband PESQ
# of what each heard against what the other sent, beside a local Opus round trip at the rate.
#
#   tools/voice_bars.sh OUTDIR CLIP_A CLIP_B SPEECH_A SPEECH_B [call_pair args, e.g. --impair ...]
#
# Needs the release example (cargo build --release --example call_pair) and a Python with
# pesq, numpy and scipy for ../shared/tools/speechq.py (PYTHON=..., default python3).
set -euo pipefail
out=$1 a=$2 b=$3 sa=$4 sb=$5
shift 5
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
mkdir -p "$out"
"$here/target/release/examples/call_pair" "$a" "$b" --out "$out" --loop --frames 750 \
    --audio "$sa" "$sb" "$@" 2>"$out/pair.err" | head -2 >"$out/pair.json"
"$py" - "$out/pair.json" <<'PY'
import json, sys
keys = ["audio_sent_frames", "audio_received_frames", "audio_concealed_ms",
        "audio_longest_gap_ms", "audio_delay_ms", "kbps_audio", "kbps_media", "kbps_wire",
        "av_offset_ms"]
for side, line in zip("AB", open(sys.argv[1])):
    d = json.loads(line)
    print(side, {k: d[k] for k in keys})
PY
"$py" "$here/../shared/tools/speechq.py" "$sb" "$out/a_received.wav" --opus-kbps 12
"$py" "$here/../shared/tools/speechq.py" "$sa" "$out/b_received.wav" --opus-kbps 12
grep "glass to glass" "$out/pair.err" || true
