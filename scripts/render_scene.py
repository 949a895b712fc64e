#!/usr/bin/env python3
"""Draws the scene of a delaytrack MCAP recording into a PNG, as a Foxglove 3-D panel would show
it at one step: the sensors (grey), every directed link j -> i as the half segment at its
receiver coloured by its delay (green 0 ... red the largest), the target's path so far (red line,
red disc now), every sensor's estimate path over the last --trail steps (thin blue) and its estimate now (blue disc, orange
when its measurement is isolated by FDI); below, MSE(k) on a log scale with the step marked.

    python3 scripts/render_scene.py --mcap run.mcap --scenario out/scenario.json --png scene.png

It reads /truth, /estimates, /errors and /mse with the `mcap` package (pip install mcap) and the
network from the run's scenario.json; numpy and the standard library draw it (no plotting
library). --step picks the step (default the last), --azimuth/--elevation the view (degrees).
"""

import argparse
import json
import struct
import sys
import zlib

import numpy as np


def read(mcap_path):
    from mcap.reader import make_reader

    series = {"/truth": [], "/estimates": [], "/errors": [], "/mse": []}
    with open(mcap_path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=list(series)):
            series[channel.topic].append(json.loads(message.data))
    for t, v in series.items():
        if not v:
            sys.exit(f"{mcap_path}: no {t} messages (not a delaytrack recording?)")
        v.sort(key=lambda m: m["step"])
    return series


class Canvas:
    def __init__(self, w, h, bg=(18, 18, 24)):
        self.px = np.zeros((h, w, 3), np.uint8)
        self.px[:] = bg
        self.w, self.h = w, h

    def disc(self, x, y, r, c):
        y0, y1 = max(0, int(y - r)), min(self.h, int(y + r) + 1)
        x0, x1 = max(0, int(x - r)), min(self.w, int(x + r) + 1)
        if y0 >= y1 or x0 >= x1:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        m = (xx - x) ** 2 + (yy - y) ** 2 <= r * r
        self.px[y0:y1, x0:x1][m] = c

    def line(self, a, b, c, width=1.0):
        n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]))) + 1
        for t in np.linspace(0.0, 1.0, n):
            x, y = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
            if width <= 1.0:
                if 0 <= int(y) < self.h and 0 <= int(x) < self.w:
                    self.px[int(y), int(x)] = c
            else:
                self.disc(x, y, width / 2, c)

    def png(self, path):
        raw = b"".join(b"\x00" + self.px[r].tobytes() for r in range(self.h))
        chunk = lambda tag, data: struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
        ihdr = struct.pack(">IIBBBBB", self.w, self.h, 8, 2, 0, 0, 0)
        with open(path, "wb") as f:
            f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def projector(points, az, el, box):
    """An orthographic view (azimuth, elevation in degrees) fitting `points` into box (x0, y0, x1, y1)."""
    a, e = np.radians(az), np.radians(el)
    right = np.array([np.cos(a), np.sin(a), 0.0])
    up = np.array([-np.sin(e) * np.sin(a), np.sin(e) * np.cos(a), np.cos(e)])
    p = np.asarray(points, float)
    u, v = p @ right, p @ up
    x0, y0, x1, y1 = box
    s = 0.92 * min((x1 - x0) / max(np.ptp(u), 1e-9), (y1 - y0) / max(np.ptp(v), 1e-9))
    cu, cv = (u.max() + u.min()) / 2, (v.max() + v.min()) / 2
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return lambda q: (cx + s * (np.dot(q, right) - cu), cy - s * (np.dot(q, up) - cv))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mcap", required=True)
    ap.add_argument("--scenario", required=True, help="the run's scenario.json (sensors, links, delays)")
    ap.add_argument("--png", required=True)
    ap.add_argument("--step", type=int, default=None)
    ap.add_argument("--trail", type=int, default=60, help="steps of each estimate's path drawn")
    ap.add_argument("--azimuth", type=float, default=35.0)
    ap.add_argument("--elevation", type=float, default=60.0)
    a = ap.parse_args()
    s = read(a.mcap)
    sc = json.load(open(a.scenario))
    pos = np.array(sc["positions"], float)
    k = len(s["/truth"]) - 1 if a.step is None else a.step
    truth = np.array([m["x"][:3] for m in s["/truth"][: k + 1]])
    est = np.array([[x[:3] for x in m["xhat"]] for m in s["/estimates"][: k + 1]])
    fdi = s["/errors"][k]["fdi"]
    W, H = 960, 900
    cv = Canvas(W, H)
    scene_box = (20, 20, W - 20, 640)
    proj = projector(np.vstack([pos, truth, est[-1]]), a.azimuth, a.elevation, scene_box)
    taus = [sc["delays"][i][j] for e in sc["edges"] for (i, j) in (e, e[::-1])]
    tmax = max(max(taus), 1)
    for e in sc["edges"]:
        for i, j in (e, e[::-1]):
            u = sc["delays"][i][j] / tmax
            mid = (pos[i] + pos[j]) / 2
            cv.line(proj(pos[i]), proj(mid), (int(255 * u), int(255 * (1 - u)), 40), width=3)
    for i in range(est.shape[1]):
        pts = [proj(p) for p in est[-a.trail :, i]]
        for p, q in zip(pts, pts[1:]):
            cv.line(p, q, (60, 90, 170))
    tp = [proj(p) for p in truth]
    for p, q in zip(tp, tp[1:]):
        cv.line(p, q, (230, 40, 40), width=2)
    for p in pos:
        cv.disc(*proj(p), 9, (170, 170, 170))
    for i, p in enumerate(est[-1]):
        cv.disc(*proj(p), 6, (255, 150, 0) if fdi[i] == "isolated" else (40, 110, 255))
    cv.disc(*tp[-1], 8, (240, 30, 30))
    # MSE(k), log scale, with the step marked
    mse = np.array([max(m["mse"], 1e-300) for m in s["/mse"]])
    x0, y0, x1, y1 = 60, 680, W - 30, H - 30
    cv.line((x0, y1), (x1, y1), (120, 120, 120))
    cv.line((x0, y0), (x0, y1), (120, 120, 120))
    lg = np.log10(mse)
    lo, hi = np.floor(lg.min()), np.ceil(lg.max())
    xs = x0 + (x1 - x0) * np.arange(len(mse)) / max(len(mse) - 1, 1)
    ys = y1 - (y1 - y0) * (lg - lo) / max(hi - lo, 1e-9)
    for d in np.arange(lo, hi + 1):
        y = y1 - (y1 - y0) * (d - lo) / max(hi - lo, 1e-9)
        cv.line((x0 - 6, y), (x0, y), (120, 120, 120))
    for p, q in zip(zip(xs, ys), list(zip(xs, ys))[1:]):
        cv.line(p, q, (240, 200, 60))
    cv.line((xs[k], y0), (xs[k], y1), (200, 200, 200))
    cv.png(a.png)
    print(json.dumps({"png": a.png, "step": k, "steps": len(mse) - 1, "mse": float(mse[k]), "log10_range": [lo, hi]}))


if __name__ == "__main__":
    main()
