"""A minimal Foxglove WebSocket protocol client for tests, on a plain socket (RFC 6455).

It speaks what a viewer needs: the upgrade with subprotocol ``foxglove.sdk.v1``, the
server's JSON ops (``serverInfo``, ``advertise``, ...), ``subscribe``, and binary
``MessageData`` (opcode 1: subscription id u32, log time u64 ns, payload), all little-endian.
Every receive has a timeout; nothing sleeps.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


class FoxgloveClient:
    def __init__(self, host: str, port: int, timeout_s: float = 10.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\n"
                f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed during the upgrade")
            head += chunk
        head, _, self._buf = head.partition(b"\r\n\r\n")
        lines = head.decode().split("\r\n")
        if not lines[0].startswith("HTTP/1.1 101"):
            raise ConnectionError(f"upgrade refused: {lines[0]}")
        self.protocol = next(
            (
                ln.split(":", 1)[1].strip()
                for ln in lines
                if ln.lower().startswith("sec-websocket-protocol:")
            ),
            None,
        )
        self.channels: dict[int, dict[str, Any]] = {}
        self.ops: list[dict[str, Any]] = []

    def close(self) -> None:
        try:
            self._send_frame(0x8, b"")
        except OSError:
            pass
        self.sock.close()

    def _recv_exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("connection closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + body)

    def recv(self) -> tuple[int, bytes]:
        """One whole message: (opcode, payload); answers pings on the way."""
        data, first_op = b"", None
        while True:
            b0, b1 = self._recv_exact(2)
            op, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._recv_exact(8))[0]
            mask = self._recv_exact(4) if b1 & 0x80 else None
            payload = self._recv_exact(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            if op == 0x9:
                self._send_frame(0xA, payload)
                continue
            if op == 0x8:
                raise ConnectionError("closed by the server")
            if op != 0:
                first_op = op
            data += payload
            if b0 & 0x80:
                return first_op or op, data

    def _keep_op(self, data: bytes) -> dict[str, Any]:
        """A JSON op: kept in :attr:`ops`, an advertisement's channels in :attr:`channels`."""
        doc: dict[str, Any] = json.loads(data)
        self.ops.append(doc)
        if doc.get("op") == "advertise":
            for ch in doc["channels"]:
                self.channels[int(ch["id"])] = ch
        return doc

    def next_op(self) -> dict[str, Any]:
        """The next JSON op (binary messages before it are returned by :meth:`next_message`)."""
        while True:
            op, data = self.recv()
            if op == 0x1:
                return self._keep_op(data)

    def wait_for_channels(self, topics: set[str]) -> dict[str, dict[str, Any]]:
        while not topics <= {ch["topic"] for ch in self.channels.values()}:
            self.next_op()
        return {
            ch["topic"]: ch for ch in self.channels.values() if ch["topic"] in topics
        }

    def subscribe(self, channel_ids: list[int]) -> dict[int, int]:
        """Subscribe to the channels; subscription id -> channel id."""
        subs = {i + 1: cid for i, cid in enumerate(channel_ids)}
        self._send_frame(
            0x1,
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": sid, "channelId": cid} for sid, cid in subs.items()
                    ],
                }
            ).encode(),
        )
        return subs

    def next_message(self) -> tuple[int, int, bytes]:
        """The next MessageData: (subscription id, log time ns, payload); JSON ops on the way
        are kept in :attr:`ops`."""
        while True:
            op, data = self.recv()
            if op == 0x2 and data[0] == MESSAGE_DATA:
                sid, t_ns = struct.unpack_from("<IQ", data, 1)
                return sid, t_ns, data[13:]
            if op == 0x1:
                self._keep_op(data)
