"""A minimal Foxglove WebSocket client: what the live view's test and the soak benchmark
attach, and a terminal check that a gimbal's `--foxglove` view is up.

    python -m skyline_tools.foxglove_client ws://HOST:8765 [--seconds 10] [--topics /tf /log]

subscribes to the topics (every advertised one by default) and prints, per topic, the
schema, how many messages arrived and at what rate (`--seconds 0`: until the server
closes the connection; `--json`: one JSON line instead).

Protocol (Foxglove WebSocket, subprotocol `foxglove.sdk.v1`): the server sends JSON
`serverInfo` and `advertise` (channel id, topic, schema name); the client sends
`subscribe` with ids of its own; each message then arrives as a binary frame: opcode 1,
the subscription id (u32 LE), the log time (u64 LE, ns), the payload (JSON here).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time

SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    def __init__(self, ws, keep: bool = True) -> None:
        """`ws`: an open websockets connection. `keep`: keep the decoded payloads
        (`messages`), or count them only (`counts`)."""
        self.ws = ws
        self.keep = keep
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, str] = {}
        self.messages: dict[str, list[tuple[int, dict]]] = {}
        self.counts: dict[str, int] = {}
        self.status: list[str] = []  # the server's status messages (errors, warnings)

    def pump(self, seconds: float, clock=time.monotonic) -> bool:
        """Receive for `seconds`: advertisements are recorded, messages decoded. False
        once the server has closed the connection."""
        from websockets.exceptions import ConnectionClosed

        end = clock() + seconds
        while clock() < end:
            try:
                m = self.ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return False
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "advertise":
                    for c in d["channels"]:
                        self.channels[c["id"]] = c
                elif d.get("op") == "unadvertise":
                    for cid in d.get("channelIds", []):
                        self.channels.pop(cid, None)
                elif d.get("op") == "status":
                    self.status.append(d.get("message", ""))
                continue
            if not m or m[0] != 1:
                continue  # another binary opcode (time, service responses)
            sub, t_ns = struct.unpack_from("<IQ", m, 1)
            topic = self.subs.get(sub, "?")
            self.counts[topic] = self.counts.get(topic, 0) + 1
            if self.keep:
                self.messages.setdefault(topic, []).append((t_ns, json.loads(m[13:])))
        return True

    def subscribe(self, *topics: str) -> None:
        """Subscribe to these advertised topics (all of them when none are named), once,
        one channel a request (a request naming a channel the server no longer knows is
        refused whole)."""
        for cid, c in list(self.channels.items()):
            if (not topics or c["topic"] in topics) and c["topic"] not in self.subs.values():
                sid = len(self.subs) + 1
                self.subs[sid] = c["topic"]
                sub = {"id": sid, "channelId": cid}
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))


def main(argv: list[str] | None = None) -> int:
    from websockets.sync.client import connect

    ap = argparse.ArgumentParser(prog="python -m skyline_tools.foxglove_client")
    ap.add_argument("url", help="ws://HOST:PORT of a --foxglove view")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--topics", nargs="*", default=[])
    ap.add_argument("--json", action="store_true", help="one JSON line: counts per topic")
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    try:
        with connect(a.url, subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
            c = FoxgloveClient(ws, keep=False)
            end = t0 + a.seconds if a.seconds > 0 else float("inf")
            while time.monotonic() < end:
                if not c.pump(min(0.5, end - time.monotonic())):
                    break
                c.subscribe(*a.topics)
    except OSError as e:
        print(f"error: cannot connect to {a.url}: {e}", file=sys.stderr)
        return 1
    dt = time.monotonic() - t0
    schemas = {ch["topic"]: ch["schemaName"] for ch in c.channels.values()}
    if a.json:
        print(json.dumps({"seconds": dt, "counts": c.counts, "schemas": schemas}))
    for topic in sorted(schemas) if not a.json else ():
        n = c.counts.get(topic, 0)
        print(f"{topic:28s} {schemas[topic]:28s} {n:7d} messages {n / dt:7.1f}/s")
    return 0 if c.counts else 1


if __name__ == "__main__":
    sys.exit(main())
