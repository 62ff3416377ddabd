"""A subscription that hears its trusted publisher only (the rule: :mod:`.sources`).

rclpy 7.1.6 hands a callback the message info without the publisher's GID (its message-info
dict has the timestamps and sequence numbers only), and its EventsExecutor cannot call
message-info callbacks at all. rcl's own take does return the GID, so this subscription takes
from rcl itself: an rclpy ``Waitable`` around an rcl subscription that rclpy creates (QoS,
type support and lifetime stay rclpy's), whose ``take_data`` calls
``rcl_take_serialized_message`` through ctypes. A foreign message is then dropped as bytes,
before it is decoded; a trusted one is decoded with ``rclpy.serialization``. Both the
SingleThreadedExecutor and the EventsExecutor run it (each puts a Waitable's subscription
on a wait set).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rclpy.type_support import check_is_valid_msg_type
from rclpy.waitable import NumberOfEntities, Waitable

from evie_ros_common.sources import SourceLock

__all__ = ["TrustedSubscription", "destroy_trusted"]

_GID_SIZE = 16  # RMW_GID_STORAGE_SIZE in Jazzy's rmw/types.h
_RCL_RET_OK = 0
_INITIAL_CAPACITY = 512  # [bytes]; rcl grows the buffer to the largest message taken


class _Allocator(ctypes.Structure):  # rcutils_allocator_t
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class _Bytes(ctypes.Structure):  # rcutils_uint8_array_t (= rcl_serialized_message_t)
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


class _Gid(ctypes.Structure):  # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_char_p),
                ("data", ctypes.c_uint8 * _GID_SIZE)]


class _MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


def _libraries() -> tuple[Any, Any]:
    """librcl and librcutils (the wheels' copies rclpy itself loaded), with signatures."""
    rcl, rcutils = ctypes.CDLL("librcl.so"), ctypes.CDLL("librcutils.so")
    rcutils.rcutils_get_default_allocator.restype = _Allocator
    rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_Bytes), ctypes.c_size_t,
                                                 ctypes.POINTER(_Allocator)]
    rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Bytes)]
    rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Bytes),
                                                ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
    rcl.rcl_take_serialized_message.restype = ctypes.c_int
    return rcl, rcutils


_RCL, _RCUTILS = _libraries()


class TrustedSubscription(Waitable):
    """A subscription to ``topic`` whose ``callback(msg) -> bool`` sees only the messages of
    the publisher ``rule`` trusts; the callback returns whether it accepted the message.

    Parameters
    ----------
    node : rclpy.node.Node
        The owner (its default callback group runs the callback).
    msg_type : type
        The message class.
    topic : str
        The topic name.
    callback : callable
        ``callback(msg) -> bool``: True if the node accepted the message (the lock-first
        rule locks onto the first publisher with an accepted message).
    qos : rclpy.qos.QoSProfile
        The subscription's QoS.
    rule : str
        ``""`` (lock onto the first valid publisher), ``"*"`` or a node name.
    """

    def __init__(self, node: Node, msg_type: type, topic: str,
                 callback: Callable[[Any], bool], qos: QoSProfile, rule: str = "") -> None:
        super().__init__(node.default_callback_group)
        check_is_valid_msg_type(msg_type)  # imports the type support rcl needs
        with node.handle:
            self._sub = _rclpy.Subscription(node.handle, msg_type, topic,
                                            qos.get_c_qos_profile())
        self.topic = self._sub.get_topic_name()  # resolved: under the node's namespace
        self._node = node
        self._msg_type = msg_type
        self._callback = callback
        self.lock = SourceLock(rule, node_of=self._node_of)
        self._buffer = _Bytes()
        allocator = _RCUTILS.rcutils_get_default_allocator()
        if _RCUTILS.rcutils_uint8_array_init(ctypes.byref(self._buffer), _INITIAL_CAPACITY,
                                             ctypes.byref(allocator)) != _RCL_RET_OK:
            self._sub.destroy_when_not_in_use()
            raise MemoryError(f"cannot allocate the receive buffer of {topic}")
        self._info = _MessageInfo()
        self._index: int | None = None
        node.add_waitable(self)

    # -- the graph ---------------------------------------------------------------------------
    def _node_of(self, gid: bytes) -> str | None:
        for info in self._node.get_publishers_info_by_topic(self.topic):
            if bytes(info.endpoint_gid[:_GID_SIZE]) == gid:
                if info.node_name.startswith("_"):  # _NODE_NAME_UNKNOWN_: not discovered yet
                    return ""
                ns = info.node_namespace.rstrip("/")
                return f"{ns}/{info.node_name}"
        return None

    def get_publisher_count(self) -> int:
        """Publishers matched with this subscription, trusted or not."""
        return self._sub.get_publisher_count()

    # -- the Waitable protocol ---------------------------------------------------------------
    def __enter__(self) -> None:
        self._sub.__enter__()

    def __exit__(self, *exc: Any) -> None:
        self._sub.__exit__(*exc)

    def get_num_entities(self) -> NumberOfEntities:
        n = NumberOfEntities()
        n.num_subscriptions = 1
        return n

    def add_to_wait_set(self, wait_set: Any) -> None:
        self._index = wait_set.add_subscription(self._sub)

    def is_ready(self, wait_set: Any) -> bool:
        return self._index is not None and wait_set.is_ready("subscription", self._index)

    def take_data(self) -> list[tuple[bytes, Any]]:
        """Every message waiting: the trusted ones decoded, the foreign ones counted."""
        taken = []
        buf, info = self._buffer, self._info
        while _RCL.rcl_take_serialized_message(self._sub.pointer, ctypes.byref(buf),
                                               ctypes.byref(info), None) == _RCL_RET_OK:
            gid = bytes(info.publisher_gid.data)
            if not self.lock.admit(gid, info.publication_sequence_number):
                continue
            data = ctypes.string_at(buf.buffer, buf.buffer_length)
            try:
                msg = deserialize_message(data, self._msg_type)
            except Exception:  # forged bytes must not stop the node  # noqa: BLE001
                self.lock.counts.undecodable += 1
                continue
            taken.append((gid, msg))
        return taken

    async def execute(self, taken: list[tuple[bytes, Any]]) -> None:
        for gid, msg in taken:
            self.lock.taken(gid, bool(self._callback(msg)))

    # -- diagnostics and teardown ------------------------------------------------------------
    def diagnostics(self, key: str) -> dict[str, str]:
        """The input's source and counts as /diagnostics values under ``key``."""
        c = self.lock.counts
        return {f"{key} source": self.lock.describe(), f"{key} foreign": str(c.foreign),
                f"{key} lost": str(c.lost)}

    def destroy(self) -> None:
        """Leave the node's wait sets and free the rcl subscription and the buffer."""
        if self in self._node.waitables:
            self._node.remove_waitable(self)
        self._sub.destroy_when_not_in_use()
        _RCUTILS.rcutils_uint8_array_fini(ctypes.byref(self._buffer))


def destroy_trusted(node: Node) -> None:
    """Free every TrustedSubscription of ``node`` (its ``destroy_node`` does not know them)."""
    for waitable in list(node.waitables):
        if isinstance(waitable, TrustedSubscription):
            waitable.destroy()
