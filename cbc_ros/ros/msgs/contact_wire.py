"""One-point contact queries and their answers as CDR bytes: the server's fast path on ``contact_query``.

The server takes ``contact_query`` as serialized bytes (a raw subscription) and publishes the answer as bytes, so
that the commonest haptic query, a force at one node in the layout :func:`~.cases.cases_to_cloud` writes
(``node`` uint32, ``fx fy fz`` float64, one point, no ``case``), costs neither rclpy's conversion of the
message to Python objects nor that of the answer back.  :meth:`ContactWire.query` recognises exactly that
layout: the bytes must be little-endian CDR of a PointCloud2 whose every field equals the template's
(``frame_id``, height 1, width 1, the four PointFields, not big-endian, point_step 28, row_step 28, 28 bytes
of data) except the stamp, the 28 data bytes, ``is_dense`` and the padding CDR leaves between fields and
after the last one (whose bytes are undefined: senders do not zero them, and DDS pads a sample to a multiple
of 4 bytes).  Anything else, and any value the fast path does not take
(a node outside the ROI, a non-finite component, a force beyond the bound, a node without response
columns), goes to the general path: the bytes are deserialized by rclpy and read by :mod:`.cases`, with every
check and its message (docs/robustness.md).  :meth:`ContactWire.answer` writes the answer's bytes, equal
after deserialization to :func:`~.cases.contact_to_cloud`'s cloud (padding zeroed).

Both templates are made by rclpy's own serializer at start-up (the node passes ``rclpy.serialization``'s
``serialize_message`` and ``deserialize_message``: the codecs do not import rclpy), and checked there: a query
template must parse back to its values and an answer must deserialize to the cloud
:func:`~.cases.contact_to_cloud` makes, or the fast path stays off (:attr:`ContactWire.enabled` false; every
query then takes the general path).
"""
from __future__ import annotations

import math
import struct

import numpy as np
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from cbc_ros.core.cbc.cases import LoadCases

_U32, _POINT, _ANSWER = struct.Struct("<I"), struct.Struct("<I3d"), struct.Struct("<II3d")
_ENCAPSULATION = b"\x00\x01"                     # CDR, little-endian (the options bytes must match the template's)


def cdr_layout(raw: bytes) -> dict:
    """Where the fields of a little-endian CDR PointCloud2 lie: ``spans`` (start, end) of every value (padding
    excluded), ``stamp`` (start of the 8 stamp bytes), ``data`` (start, end) and ``dense`` (offset of
    is_dense).  Raises ValueError for bytes it cannot walk (used on templates only)."""
    if raw[:2] != _ENCAPSULATION:
        raise ValueError("not little-endian CDR")
    origin, pos, spans, at = 4, 4, [], {}

    def take(size, align):
        nonlocal pos
        pos = origin + -(-(pos - origin) // align) * align
        start, pos = pos, pos + size
        if pos > len(raw):
            raise ValueError("CDR bytes end inside a field")
        spans.append((start, pos))
        return start

    def u32():
        start = take(4, 4)
        return _U32.unpack_from(raw, start)[0]

    def string():
        n = u32()
        take(n, 1)

    at["stamp"] = take(8, 4)                     # sec int32, nanosec uint32
    string()                                     # frame_id
    u32()                                        # height
    u32()                                        # width
    for _ in range(u32()):                       # fields
        string()
        u32()                                    # offset
        take(1, 1)                               # datatype
        u32()                                    # count
    take(1, 1)                                   # is_bigendian
    u32()                                        # point_step
    u32()                                        # row_step
    n = u32()                                    # data
    at["data"] = (take(n, 1), pos)
    at["dense"] = take(1, 1)
    if pos != len(raw):
        raise ValueError(f"{len(raw) - pos} bytes after is_dense")
    return {"spans": spans, **at}


class ContactWire:
    """Templates of the one-point contact force query and of its answer for a ROI frame (module docstring)."""

    def __init__(self, frame_id: str, n_nodes: int, dim: int, serialize_message, deserialize_message):
        from .cases import cases_to_cloud, contact_to_cloud
        self.n, self.dim = int(n_nodes), int(dim)
        self._contact_to_cloud, self._serialize, self._deserialize = contact_to_cloud, serialize_message, \
            deserialize_message
        try:
            query = serialize_message(cases_to_cloud(Header(frame_id=frame_id), "force", [[0.0, 0.0, 0.0]], [0]))
            q = cdr_layout(query)
            self._query = query
            self._stamp = q["stamp"]
            self._data = q["data"]
            self._length = len(query)
            # every value but the stamp, the data and is_dense must be the template's (adjacent ones compared at once)
            spans = [[a, b] for a, b in q["spans"] if a != self._stamp and a != q["dense"] and (a, b) != self._data]
            merged = spans[:1]
            for a, b in spans[1:]:
                if a == merged[-1][1]:
                    merged[-1][1] = b
                else:
                    merged.append([a, b])
            self._checks = [(a, query[a:b]) for a, b in merged]
            if self._data[1] - self._data[0] != _POINT.size:
                raise ValueError(f"the query template has {self._data[1] - self._data[0]} data bytes")
            zero = LoadCases("force", np.zeros(1, np.int64), np.zeros((1, dim)), np.zeros(1, np.int64), 1)
            answer = serialize_message(contact_to_cloud(Header(frame_id=frame_id), zero, np.zeros((1, dim))))
            a = cdr_layout(answer)
            if a["data"][1] - a["data"][0] != _ANSWER.size:
                raise ValueError(f"the answer template has {a['data'][1] - a['data'][0]} data bytes")
            clean = bytearray(len(answer))               # the template's values, its padding zeroed
            for s, e in [(0, 4)] + a["spans"]:           # the encapsulation, then every value
                clean[s:e] = answer[s:e]
            self._head = bytes(clean[:a["stamp"]])
            self._middle = bytes(clean[a["stamp"] + 8:a["data"][0]])
            self._tail = bytes(-len(answer) % 4)           # zeros to a multiple of 4, as DDS sends a serialized message
            self.enabled = self._self_check(frame_id)
        except Exception:  # noqa: BLE001  (templates the fast path cannot use: it stays off, the general path answers)
            self.enabled = False

    def _self_check(self, frame_id: str) -> bool:
        """The templates parse and answer as the general path would (module docstring)."""
        from .cases import cases_to_cloud
        h = Header(frame_id=frame_id)
        h.stamp.sec, h.stamp.nanosec = 123456, 789
        f = [0.5, -0.25, 0.125] if self.dim == 3 else [0.5, -0.25, 0.0]
        raw = self._serialize(cases_to_cloud(h, "force", [f], [self.n - 1]))
        got = self.query(raw)
        if got is None or got[1] != self.n - 1 or list(got[2]) != f or got[0] != raw[self._stamp:self._stamp + 8]:
            return False
        u = tuple(float(v) for v in (1.5, -2.5, 3.25)[:self.dim])
        cases = LoadCases("force", np.array([self.n - 1]), np.zeros((1, self.dim)), np.zeros(1, np.int64), 1)
        return self._deserialize(self.answer(got[0], self.n - 1, u), PointCloud2) == \
            self._contact_to_cloud(h, cases, np.array([u]))

    def query(self, raw: bytes):
        """``(stamp bytes, node, (fx, fy, fz))`` of a one-point contact force query in the template's layout, or
        None for any other message (the general path then reads it).  The node and the values are not checked
        here (the caller does: node < n, finite, within the bound)."""
        if not self._length <= len(raw) <= self._length + 3 or raw[:2] != _ENCAPSULATION:
            return None                         # (a sender's DDS pads the bytes to a multiple of 4)
        for at, value in self._checks:
            if raw[at:at + len(value)] != value:
                return None
        node, fx, fy, fz = _POINT.unpack_from(raw, self._data[0])
        return raw[self._stamp:self._stamp + 8], node, (fx, fy, fz)

    def answer(self, stamp: bytes, node: int, u) -> bytes:
        """The CDR bytes of the contact answer at ``node`` with displacement ``u`` (d floats) and the query's
        ``stamp`` bytes: the cloud of :func:`~.cases.contact_to_cloud`."""
        ux, uy, uz = (u[0], u[1], u[2]) if len(u) == 3 else (u[0], u[1], 0.0)
        dense = b"\x01" if math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz) else b"\x00"
        return b"".join((self._head, stamp, self._middle, _ANSWER.pack(node, 0, ux, uy, uz), dense, self._tail))
