#!/usr/bin/env python3
"""A small Foxglove WebSocket client: connects to a live view (`delaytrack launch --foxglove`,
`delaytrack watch --foxglove`), subscribes to some topics and counts the messages it receives.

    python3 scripts/foxglove_client.py --url ws://127.0.0.1:8765 --topics /scene,/mse --min 100

It retries the connection until --timeout (the server starts once the launch is running), and
prints one JSON object: the messages per topic, whether their log times increase, the last
/mse value, the channels advertised. Exit 0 when every topic got --min messages, else 1.
It speaks the protocol `foxglove.sdk.v1` (JSON text frames for advertise/subscribe, binary
frames: opcode 1, subscription id u32 LE, log time u64 LE, payload). Needs `websockets`.
"""

import argparse
import asyncio
import json
import struct
import sys
import time


async def run(url, topics, minimum, timeout):
    import websockets

    deadline = time.monotonic() + timeout
    ws = None
    while ws is None:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=2, max_size=None)
        except (OSError, asyncio.TimeoutError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > deadline:
                return {"error": f"no server at {url} after {timeout} s"}
            await asyncio.sleep(0.05)
    counts = {t: 0 for t in topics}
    increasing = {t: True for t in topics}
    last_time = {}
    by_sub = {}
    advertised = {}
    last_mse = None
    try:
        while time.monotonic() < deadline and any(c < minimum for c in counts.values()):
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.05, deadline - time.monotonic()))
            except (asyncio.TimeoutError, websockets.exceptions.ConnectionClosed):
                break
            if isinstance(msg, str):
                j = json.loads(msg)
                if j.get("op") == "advertise":
                    subs = []
                    for ch in j["channels"]:
                        advertised[ch["topic"]] = {"encoding": ch["encoding"], "schemaName": ch["schemaName"]}
                        if ch["topic"] in counts and ch["topic"] not in by_sub.values():
                            sid = len(by_sub) + 1
                            by_sub[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if len(msg) < 13 or msg[0] != 1:
                continue
            sid, log_time = struct.unpack_from("<IQ", msg, 1)
            topic = by_sub.get(sid)
            if topic is None:
                continue
            counts[topic] += 1
            if topic in last_time and log_time <= last_time[topic]:
                increasing[topic] = False
            last_time[topic] = log_time
            if topic == "/mse":
                last_mse = json.loads(msg[13:])
    finally:
        await ws.close()
    return {"received": counts, "log_time_increasing": increasing, "last_mse": last_mse, "advertised": advertised}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="ws://127.0.0.1:8765")
    ap.add_argument("--topics", default="/scene,/mse")
    ap.add_argument("--min", type=int, default=100, help="messages wanted on every topic")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds for all of it")
    a = ap.parse_args()
    topics = [t for t in a.topics.split(",") if t]
    r = asyncio.run(run(a.url, topics, a.min, a.timeout))
    print(json.dumps(r))
    ok = "received" in r and all(c >= a.min for c in r["received"].values())
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
