"""A minimal Foxglove WebSocket client for the tests: subscribe to every channel the server advertises, count
messages."""

from __future__ import annotations

import json
import struct
import time
from collections import Counter

from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk servers speak (the older foxglove.websocket.v1 framing)
MESSAGE_DATA = 0x01


def collect(url: str, seconds: float, connect_timeout: float = 10.0) -> Counter[str]:
    """Messages per topic received in `seconds`, subscribed to every channel the server advertises."""
    counts: Counter[str] = Counter()
    topics: dict[int, str] = {}  # subscription id -> topic
    deadline = time.monotonic() + connect_timeout
    while True:
        try:
            ws = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=2.0)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with ws:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                frame = ws.recv(timeout=left)
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        sub_id = len(topics) + 1
                        topics[sub_id] = ch["topic"]
                        subs.append({"id": sub_id, "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame and frame[0] == MESSAGE_DATA:
                (sub_id,) = struct.unpack_from("<I", frame, 1)
                counts[topics.get(sub_id, "?")] += 1
    return counts


if (
    __name__ == "__main__"
):  # python tests/foxglove_client.py URL SECONDS: the counts as JSON (run inside a test's network namespace)
    import sys

    print(json.dumps(collect(sys.argv[1], float(sys.argv[2]), connect_timeout=30.0)))
