"""A client of the Foxglove WebSocket protocol on ``websockets``, for tests/test_live.py and
benchmarks/bench_live.py: the advertised channels, subscriptions and MessageData frames.

The SDK's server (foxglove-sdk 0.30, as foxglove_bridge 3.x) speaks the protocol under the
subprotocol name ``foxglove.sdk.v1``: foxglove.websocket.v1 renamed, the same messages; it
refuses the old name.
"""

from __future__ import annotations

import asyncio
import json
import struct
import time

from websockets.asyncio.client import connect

__all__ = ["MESSAGE_DATA", "SUBPROTOCOL", "Client"]

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode: uint8 op, uint32 subscription id, uint64 log time, CDR


class Client:
    """A Foxglove WebSocket client: the advertised channels, subscriptions, MessageData."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.frames: list[tuple[int, int, bytes, int]] = []  # sub id, log time, CDR, recv ns

    @classmethod
    async def open(cls, port: int, timeout: float = 30.0, **kwargs) -> Client:
        deadline = time.monotonic() + timeout
        while True:  # the bridge process takes a few seconds to come up
            try:
                ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                   **kwargs)
                return cls(ws)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.2)

    async def read(self, seconds: float) -> None:
        """Take frames for ``seconds``: advertisements and MessageData."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), left)
            except TimeoutError:
                return
            if isinstance(frame, bytes):
                assert frame[0] == MESSAGE_DATA
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                self.frames.append((sub, log_time, frame[13:], time.time_ns()))
                continue
            op = json.loads(frame)
            if op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})

    async def until_advertised(self, topics, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not set(topics) <= set(self.channels) and time.monotonic() < deadline:
            await self.read(0.2)

    async def until_frames(self, n: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.frames) < n and time.monotonic() < deadline:
            await self.read(0.1)

    async def subscribe(self, sub_id: int, topic: str) -> None:
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub_id, "channelId": self.channels[topic]["id"]}]}))

    async def unsubscribe(self, sub_id: int) -> None:
        await self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [sub_id]}))
