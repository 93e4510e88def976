"""Approximate-time pairing of colour, depth and camera_info messages by header stamp (no rclpy, no
message_filters: those have no wheels).

A frame is the newest colour message with a depth message within ``slop_ns`` of its stamp (``use_depth``) and a
camera_info: the one nearest in stamp within the slop, else the latest received (a driver's intrinsics do not
change). Emitting a frame drops every colour/depth message at or before it: an old unmatched message is never
waited for, and the buffers hold at most ``history`` messages each (bounded memory).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Frame:
    """One synchronised frame: the colour message's ``stamp_ns`` and ``frame_id``, the messages (``depth`` None
    without depth)."""

    stamp_ns: int
    frame_id: str
    color: Any
    depth: Any
    info: Any


class FrameSync:
    def __init__(self, slop_s: float = 0.02, use_depth: bool = True, history: int = 8):
        self.slop_ns = int(round(float(slop_s) * 1e9))
        self.use_depth = bool(use_depth)
        self._color: deque = deque(maxlen=int(history))
        self._depth: deque = deque(maxlen=int(history))
        self._info: deque = deque(maxlen=int(history))

    @staticmethod
    def _stamp(msg) -> int:
        return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)

    def add_color(self, msg) -> Frame | None:
        self._color.append((self._stamp(msg), msg))
        return self._match()

    def add_depth(self, msg) -> Frame | None:
        if not self.use_depth:
            return None
        self._depth.append((self._stamp(msg), msg))
        return self._match()

    def add_info(self, msg) -> Frame | None:
        self._info.append((self._stamp(msg), msg))
        return self._match()

    def _nearest(self, buf, stamp: int):
        best = min(buf, key=lambda e: abs(e[0] - stamp), default=None)
        return best if best is not None and abs(best[0] - stamp) <= self.slop_ns else None

    def _match(self) -> Frame | None:
        if not self._info:
            return None
        for ts, color in sorted(self._color, key=lambda e: -e[0]):
            depth = None
            if self.use_depth:
                d = self._nearest(self._depth, ts)
                if d is None:
                    continue
                depth = d[1]
            info = self._nearest(self._info, ts) or max(self._info, key=lambda e: e[0])
            self._color = deque((e for e in self._color if e[0] > ts), maxlen=self._color.maxlen)
            if depth is not None:
                dts = self._stamp(depth)
                self._depth = deque((e for e in self._depth if e[0] > max(ts, dts)), maxlen=self._depth.maxlen)
            return Frame(ts, str(color.header.frame_id), color, depth, info[1])
        return None
