#!/usr/bin/env python3
"""A clip with a hand raised over the face, for the codec's novelty bars (issue 22).

People touch their face in every call, and no licensed clip of that is in shared/: this draws a
shaded, textured hand (palm, four fingers, thumb, soft edges) into a .y4m (yuv420p) that rises
from below the frame to cover the mouth at TARGET_X,TARGET_Y, stays there with a small wobble
for HOLD frames, and goes down again. Needs numpy.

    tools/hand_clip.py IN.y4m OUT.y4m TARGET_X TARGET_Y [--start 20] [--hold 40] [--scale 1]
"""
import argparse

import numpy as np


def read_y4m(path):
    data = open(path, "rb").read()
    end = data.index(b"\n")
    header = data[:end].decode()
    fields = {f[0]: f[1:] for f in header.split()[1:]}
    w, h = int(fields["W"]), int(fields["H"])
    if not fields.get("C", "420").startswith("420"):
        raise SystemExit(f"{path}: only 4:2:0 clips ({header})")
    size = w * h * 3 // 2
    frames, pos = [], end + 1
    while pos < len(data):
        nl = data.index(b"\n", pos)
        frames.append(np.frombuffer(data[nl + 1 : nl + 1 + size], np.uint8).copy())
        pos = nl + 1 + size
    return header, w, h, frames


def capsule(xx, yy, a, b, r):
    """Signed distance to the segment a-b, minus the radius."""
    ax, ay = a
    bx, by = b
    px, py = xx - ax, yy - ay
    dx, dy = bx - ax, by - ay
    t = np.clip((px * dx + py * dy) / max(dx * dx + dy * dy, 1e-6), 0, 1)
    return np.hypot(px - t * dx, py - t * dy) - r


def hand(w, h, cx, cy, s, rng_tex):
    """RGB (float) and alpha of a hand whose fingertips reach about (cx, cy - 10 s)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    parts = []
    # Palm below the fingers, an ellipse.
    palm = np.hypot((xx - cx) / (34 * s), (yy - (cy + 48 * s)) / (40 * s)) - 1.0
    parts.append(palm * 30 * s)
    for i, dx in enumerate((-24, -8, 8, 24)):
        top = cy - (10 if i in (1, 2) else 2) * s
        parts.append(capsule(xx, yy, (cx + dx * s, cy + 30 * s), (cx + dx * s * 1.05, top), 8.5 * s))
    parts.append(capsule(xx, yy, (cx + 30 * s, cy + 62 * s), (cx + 50 * s, cy + 28 * s), 9 * s))
    d = np.minimum.reduce(parts)
    alpha = np.clip(0.5 - d, 0, 1)
    # Shading: lighter towards each part's middle, a fold between fingers, the texture of skin.
    shade = np.clip(-d / (9 * s), 0, 1) ** 0.5
    base = np.array([214, 160, 128], np.float32)
    rgb = base[None, None, :] * (0.72 + 0.28 * shade[..., None])
    tex = rng_tex[:h, :w]
    rgb += tex[..., None] * 4.0
    return np.clip(rgb, 0, 255), alpha


def to_yuv(rgb):
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    y = 16 + 0.257 * r + 0.504 * g + 0.098 * b
    u = 128 - 0.148 * r - 0.291 * g + 0.439 * b
    v = 128 + 0.439 * r - 0.368 * g - 0.071 * b
    return y, u, v


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("x", type=float)
    ap.add_argument("y", type=float)
    ap.add_argument("--start", type=int, default=20)
    ap.add_argument("--hold", type=int, default=40)
    ap.add_argument("--scale", type=float, default=1.0)
    a = ap.parse_args()
    header, w, h, frames = read_y4m(a.input)
    rng = np.random.default_rng(7)
    # A texture that moves with the hand: drawn once, bigger than the frame, shifted with it.
    tex = rng.normal(0, 1, (3 * h, 3 * w)).astype(np.float32)
    # Pores and creases are a few pixels wide, not single-pixel noise.
    tex = sum(np.roll(np.roll(tex, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 3.0
    rise = 10
    below = h + 80 * a.scale
    out = open(a.output, "wb")
    out.write(header.encode() + b"\n")
    for i, f in enumerate(frames):
        t = i - a.start
        if 0 <= t < rise:
            k = (t + 1) / rise
        elif rise <= t < rise + a.hold:
            k = 1.0
        elif rise + a.hold <= t < 2 * rise + a.hold:
            k = 1.0 - (t - rise - a.hold + 1) / rise
        else:
            k = 0.0
        if k > 0:
            wob = 3.0 * np.sin(0.3 * t)
            cx = a.x + wob
            cy = below + (a.y - below) * k
            ox, oy = int(h - cy) % h, int(w - cx) % w
            rgb, alpha = hand(w, h, cx, cy, a.scale, tex[oy : oy + h, ox : ox + w])
            y, u, v = to_yuv(rgb)
            n = w * h
            Y = f[:n].reshape(h, w).astype(np.float32)
            U = f[n : n + n // 4].reshape(h // 2, w // 2).astype(np.float32)
            V = f[n + n // 4 :].reshape(h // 2, w // 2).astype(np.float32)
            Y = Y * (1 - alpha) + y * alpha
            a2 = alpha.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
            u2 = u.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
            v2 = v.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
            U = U * (1 - a2) + u2 * a2
            V = V * (1 - a2) + v2 * a2
            f = np.concatenate([Y.ravel(), U.ravel(), V.ravel()]).round().clip(0, 255).astype(np.uint8)
        out.write(b"FRAME\n")
        out.write(f.tobytes())
    out.close()


if __name__ == "__main__":
    main()
