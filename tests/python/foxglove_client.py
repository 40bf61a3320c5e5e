"""A Foxglove WebSocket viewer, as the Foxglove app is one: connects to a server speaking the
Foxglove WebSocket protocol (subprotocol foxglove.sdk.v1, the current name of
foxglove.websocket.v1), takes the advertised channels, subscribes to some topics and collects
their messages.

    python foxglove_client.py --url ws://127.0.0.1:8765 --topic /nav/location_fix:50 --topic /health/log:1

Each --topic is TOPIC or TOPIC:N (N messages wanted, default --count); the client returns
once every topic has its N.

Prints one JSON object: {"subprotocol", "server": serverInfo, "channels": [advertised
channels], "messages": {topic: [{"log_time": ns, "data": decoded JSON message}]}}. Only JSON
message encodings are decoded (the location fix, pose, trajectory and health log); other
channels' payloads are reported by size. Exits 1 with a message when the server cannot be
reached, 2 when a topic is not advertised, 3 when the messages did not come in time.
"""

import argparse
import json
import struct
import sys
import time

from websockets.sync.client import connect

# Offered in this order; the server picks one. The protocol is the same under both names.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
# Binary opcode of a server's MessageData frame.
MESSAGE_DATA = 0x01


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--topic", action="append", required=True)
    ap.add_argument("--count", type=int, default=20, help="messages per topic")
    ap.add_argument("--timeout-s", type=float, default=60.0)
    ap.add_argument(
        "--hold-s",
        type=float,
        default=0.0,
        help="after collecting, stay connected and subscribed this long (a viewer left open)",
    )
    a = ap.parse_args()

    deadline = time.monotonic() + a.timeout_s
    ws = None
    last_error = None
    # The server may still be starting: try until the deadline.
    while ws is None and time.monotonic() < deadline:
        try:
            ws = connect(a.url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=5)
        except OSError as e:
            last_error = e
            time.sleep(0.2)
    if ws is None:
        print(f"cannot connect to {a.url}: {last_error}", file=sys.stderr)
        return 1

    out = {"subprotocol": ws.subprotocol, "server": None, "channels": [], "messages": {}}
    by_topic = {}
    subs = {}  # subscription id -> (topic, encoding)
    wanted = {}
    for t in a.topic:
        name, _, n = t.partition(":")
        wanted[name] = int(n) if n else a.count
    # Channels are advertised right after serverInfo; a topic not seen within 5 s is absent.
    advertise_until = time.monotonic() + 5.0
    with ws:
        while True:
            now = time.monotonic()
            if now > deadline:
                have = {t: len(m) for t, m in out["messages"].items()}
                print(f"timed out: messages per topic {have}", file=sys.stderr)
                print(json.dumps(out))
                return 3
            if not all(t in by_topic for t in wanted) and now > advertise_until:
                missing = sorted(wanted.keys() - by_topic.keys())
                print(f"not advertised: {missing}; have {sorted(by_topic)}", file=sys.stderr)
                print(json.dumps(out))
                return 2
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                op = msg.get("op")
                if op == "serverInfo":
                    out["server"] = msg
                elif op == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        out["channels"].append(ch)
                        by_topic[ch["topic"]] = ch
                        if ch["topic"] in wanted:
                            sid = len(subs) + 1
                            subs[sid] = (ch["topic"], ch["encoding"])
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if not frame or frame[0] != MESSAGE_DATA:
                continue
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            payload = frame[13:]
            topic, encoding = subs.get(sid, (None, None))
            if topic is None:
                continue
            got = out["messages"].setdefault(topic, [])
            if len(got) >= wanted[topic]:
                continue
            if encoding == "json":
                data = json.loads(payload)
            else:
                data = {"bytes": len(payload)}
            got.append({"log_time": log_time, "data": data})
            if all(len(out["messages"].get(t, [])) >= n for t, n in wanted.items()):
                break
        hold_until = time.monotonic() + a.hold_s
        while time.monotonic() < hold_until:
            try:
                ws.recv(timeout=0.5)
            except TimeoutError:
                pass
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
