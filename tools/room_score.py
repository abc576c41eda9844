#!/usr/bin/env python3
"""Scores a room from tools/room_call.sh: `tools/room_score.py OUT CLIP:WAV:NAME ...` (the same
participants). For each participant and each other one it saw: frames and voice frames
received and concealed, the sealed kbit/s, and the face SSIM of its recording against the
other's clip (`facecall compare --loop --landmarks`)."""
import json, os, subprocess, sys

out, parts = sys.argv[1], sys.argv[2:]
fc = os.environ.get("FACECALL", "target/release/facecall")
lm = os.environ.get("LANDMARKS", "../shared/data/landmarks")
people = {}
for p in parts:
    clip, wav, name = p.split(":")[:3]
    people[name] = dict(clip=clip, report=json.load(open(f"{out}/{name}.json")))
by_id = {v["report"]["id"]: (k, v["clip"]) for k, v in people.items()}
rows = []
for name, v in people.items():
    r = v["report"]
    for peer in r["peers"]:
        other, clip = by_id.get(peer["id"], ("?", None))
        sent = people[other]["report"] if other in people else None
        ssim = None
        if clip:
            ref = os.path.join(lm, os.path.basename(clip).replace(".y4m", ".ref.jsonl"))
            cmd = [fc, "compare", f"{out}/{name}/{peer['id']}.y4m", clip, "--from",
                   str(peer["first_index"]), "--loop"]
            if os.path.exists(ref):
                cmd += ["--landmarks", ref]
            res = subprocess.run(cmd, capture_output=True, text=True)
            try:
                d = json.loads(res.stdout.strip().splitlines()[-1])
                ssim = d["face"]["ssim"] if "face" in d else d["frame"]["ssim"]
            except Exception:
                pass
        row = dict(viewer=name, peer=other, frames=peer["received_frames"],
                   concealed=peer["concealed_frames"],
                   sent=sent["sent_frames"] if sent else None,
                   voice=peer["audio_received_frames"], voice_concealed=peer["audio_concealed_frames"],
                   voice_sent=sent["audio_sent_frames"] if sent else None,
                   kbps=round(peer["kbps_wire"], 2), setup_ms=peer["setup_ms"],
                   first_frame_ms=peer["first_frame_ms"],
                   face_ssim=round(ssim, 4) if ssim is not None else None)
        rows.append(row)
        print(json.dumps(row))
for name, v in people.items():
    r = v["report"]
    print(json.dumps(dict(participant=name, ended=r["ended"], kbps_published=round(r["kbps_published"], 2),
                          kbps_wire=round(r["kbps_wire"], 2), kbps_wire_received=round(r["kbps_wire_received"], 2))))
