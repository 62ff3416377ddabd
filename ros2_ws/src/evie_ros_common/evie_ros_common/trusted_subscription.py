"""A subscription that hears its trusted publisher only (the rule: :mod:`.sources`).

Publishers are told apart by the GID the middleware gives with every message. How this
subscription gets it depends on the rclpy it runs on, chosen once per process
(:func:`take_route`):

``rclpy``
    rclpy's own message info carries the publisher's GID (``MessageInfo.publisher_gid``,
    rclpy 10 and later): a plain raw subscription whose callback takes the message info.
``rcl``
    rclpy 7.1.x hands a callback the timestamps and sequence numbers without the GID, and its
    EventsExecutor cannot call message-info callbacks at all; rcl's own take returns it. An
    rclpy ``Waitable`` around an rcl subscription that rclpy creates (QoS, type support and
    lifetime stay rclpy's) calls ``rcl_take_serialized_message`` through ctypes, from the
    librcl rclpy itself links (symbols resolved through rclpy's extension module, never a
    soname search), with structs that :mod:`.rmw_structs` checked, at start, against the
    installed rmw headers as the build compiled them. Both executors run it.
``any``
    Neither is available (the check refused), and the rule is ``'*'``: a plain raw
    subscription without GIDs, taking every publisher (nothing is counted foreign or lost).

Any other rule without a GID is refused in one line that names the way out (``'*'``). A
foreign message is dropped as bytes, before it is decoded; a trusted one is decoded with
``rclpy.serialization``.
"""

from __future__ import annotations

import ctypes
import functools
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rclpy.type_support import check_is_valid_msg_type
from rclpy.waitable import NumberOfEntities, Waitable

from evie_ros_common import rmw_structs
from evie_ros_common.errors import RosCommonError
from evie_ros_common.rmw_structs import Allocator, Bytes, MessageInfo
from evie_ros_common.sources import ANY, SourceLock

__all__ = ["TrustedSubscription", "TakeRefusedError", "destroy_trusted", "take_route",
           "rcl_take_refusal", "rcl_library"]

_RCL_RET_OK = 0
_INITIAL_CAPACITY = 512  # [bytes]; rcl grows the buffer to the largest message taken
RCLPY, RCL, PLAIN = "rclpy", "rcl", "any"


class TakeRefusedError(RosCommonError):
    """The publisher check cannot be made here (the message says why and the way out)."""


# -- which route, checked once per process ---------------------------------------------------
def _package_version(package: str) -> str | None:
    """The ``<version>`` of an installed package's package.xml (ament index), None if none."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        root = ElementTree.parse(Path(get_package_share_directory(package)) / "package.xml")
    except (PackageNotFoundError, OSError, ElementTree.ParseError):
        return None
    text = root.findtext("version")
    return text.strip() if text else None


def _layout() -> dict[str, Any] | None:
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        path = Path(get_package_share_directory("evie_rmw_layout")) / "rmw_layout.json"
        return rmw_structs.read_layout(path)
    except (PackageNotFoundError, OSError, ValueError):
        return None


@functools.cache
def rcl_take_refusal() -> str | None:
    """Why the rcl take must not be used in this process (rclpy's version, the build's rmw
    layout against the installed rmw: :func:`evie_ros_common.rmw_structs.take_refusal`), or
    None."""
    return rmw_structs.take_refusal(
        _package_version("rclpy"),
        {pkg: _package_version(pkg) for pkg in ("rmw", "rcutils")}, _layout())


def _rclpy_gives_gid() -> bool:
    """Whether rclpy's message info carries the publisher GID (rclpy's ``MessageInfo``
    declares ``publisher_gid``: rclpy 10 and later; 7.1.6 has no MessageInfo type)."""
    import rclpy.subscription

    info = getattr(rclpy.subscription, "MessageInfo", None)
    return "publisher_gid" in getattr(info, "__annotations__", {})


def take_route(rule: str, source_param: str) -> str:
    """The route (module docstring) of an input with source rule ``rule``.

    Raises
    ------
    TakeRefusedError
        No GID route here and ``rule`` is not ``'*'``: one line naming ``source_param``.
    """
    if _rclpy_gives_gid():
        return RCLPY
    why = rcl_take_refusal()
    if why is None:
        return RCL
    if rule == ANY:
        return PLAIN
    raise TakeRefusedError(
        f"{source_param}: cannot tell publishers apart here ({why}); the rcl take is refused "
        f"rather than risked; {source_param}: '*' takes every publisher without it")


@functools.cache
def _rcl() -> ctypes.CDLL:
    """rclpy's extension module opened again (the same handle): a symbol looked up on it
    resolves in the libraries it links, in its load order, so ``rcl_*`` is the librcl
    rclpy itself uses (and ``rcutils_*`` its librcutils), whatever else a path holds."""
    from rclpy.impl.implementation_singleton import rclpy_implementation

    lib = ctypes.CDLL(rclpy_implementation.__file__)
    lib.rcutils_get_default_allocator.restype = Allocator
    lib.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(Bytes), ctypes.c_size_t,
                                             ctypes.POINTER(Allocator)]
    lib.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(Bytes)]
    lib.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(Bytes),
                                                ctypes.POINTER(MessageInfo), ctypes.c_void_p]
    lib.rcl_take_serialized_message.restype = ctypes.c_int
    return lib


class _DlInfo(ctypes.Structure):  # glibc's Dl_info (dlfcn.h)
    _fields_ = [("dli_fname", ctypes.c_char_p), ("dli_fbase", ctypes.c_void_p),
                ("dli_sname", ctypes.c_char_p), ("dli_saddr", ctypes.c_void_p)]


def rcl_library() -> str:
    """The path of the library ``rcl_take_serialized_message`` is taken from (``dladdr``)."""
    libc = ctypes.CDLL(None)
    info = _DlInfo()
    address = ctypes.cast(_rcl().rcl_take_serialized_message, ctypes.c_void_p)
    if not libc.dladdr(address, ctypes.byref(info)) or not info.dli_fname:
        return ""
    return info.dli_fname.decode()


# -- the subscription ------------------------------------------------------------------------
_BY_NODE: weakref.WeakKeyDictionary[Node, list[TrustedSubscription]] = \
    weakref.WeakKeyDictionary()


class TrustedSubscription:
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
    source_param : str
        The node's parameter that holds ``rule`` (named in a refusal).

    Raises
    ------
    TakeRefusedError
        The publisher GIDs are not available here and ``rule`` is not ``'*'``.
    """

    def __init__(self, node: Node, msg_type: type, topic: str,
                 callback: Callable[[Any], bool], qos: QoSProfile, rule: str = "",
                 source_param: str = "source") -> None:
        self.route = take_route(rule, source_param)
        self._node = node
        self._msg_type = msg_type
        self._callback = callback
        self.lock = SourceLock(rule, node_of=self._node_of)
        self._take: _RclTake | None = None
        self._sub = None
        if self.route == RCL:
            self._take = _RclTake(node, msg_type, topic, qos, self.lock, self._decode,
                                  self._deliver)
            self.topic = self._take.topic
        else:
            on_message = self._on_message_with_info if self.route == RCLPY else \
                self._on_message
            self._sub = node.create_subscription(msg_type, topic, on_message, qos, raw=True)
            self.topic = self._sub.topic_name  # resolved: under the node's namespace
        _BY_NODE.setdefault(node, []).append(self)

    # -- the graph ---------------------------------------------------------------------------
    def _node_of(self, gid: bytes) -> str | None:
        for info in self._node.get_publishers_info_by_topic(self.topic):
            if bytes(info.endpoint_gid[:len(gid)]) == gid:
                if info.node_name.startswith("_"):  # _NODE_NAME_UNKNOWN_: not discovered yet
                    return ""
                ns = info.node_namespace.rstrip("/")
                return f"{ns}/{info.node_name}"
        return None

    def get_publisher_count(self) -> int:
        """Publishers matched with this subscription, trusted or not."""
        handle = self._take.handle if self._take is not None else self._sub.handle
        return handle.get_publisher_count()

    # -- messages ----------------------------------------------------------------------------
    def _decode(self, data: bytes) -> Any | None:
        """The message of admitted bytes; None (counted) when they do not decode."""
        try:
            return deserialize_message(data, self._msg_type)
        except Exception:  # forged bytes must not stop the node  # noqa: BLE001
            self.lock.counts.undecodable += 1
            return None

    def _deliver(self, gid: bytes, msg: Any) -> None:
        self.lock.taken(gid, bool(self._callback(msg)))

    def _on_message_with_info(self, data: bytes, info: dict[str, Any]) -> None:
        """The rclpy route: the GID from rclpy's message info."""
        gid = bytes((info.get("publisher_gid") or {}).get("data", b""))
        if not self.lock.admit(gid, info.get("publication_sequence_number") or 0):
            return
        msg = self._decode(data)
        if msg is not None:
            self._deliver(gid, msg)

    def _on_message(self, data: bytes) -> None:
        """The 'any' route: no GIDs, every publisher is trusted."""
        msg = self._decode(data)
        if msg is not None:
            self._deliver(b"", msg)

    # -- diagnostics and teardown ------------------------------------------------------------
    def diagnostics(self, key: str) -> dict[str, str]:
        """The input's source, counts and route as /diagnostics values under ``key``."""
        c = self.lock.counts
        return {f"{key} source": self.lock.describe(), f"{key} foreign": str(c.foreign),
                f"{key} lost": str(c.lost), f"{key} take": {
                    RCL: "rcl (layout checked)", RCLPY: "rclpy message info",
                    PLAIN: "rclpy, no publisher GIDs: foreign and lost not counted"}[self.route]}

    def destroy(self) -> None:
        """Free the subscription (and the rcl take's buffer)."""
        if self._take is not None:
            self._take.destroy()
            self._take = None
        if self._sub is not None:
            self._node.destroy_subscription(self._sub)
            self._sub = None
        mine = _BY_NODE.get(self._node, [])
        if self in mine:
            mine.remove(self)


class _RclTake(Waitable):
    """The rcl route: a Waitable around rclpy's rcl subscription that takes with rcl."""

    def __init__(self, node: Node, msg_type: type, topic: str, qos: QoSProfile,
                 lock: SourceLock, decode: Callable[[bytes], Any | None],
                 deliver: Callable[[bytes, Any], None]) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation

        super().__init__(node.default_callback_group)
        check_is_valid_msg_type(msg_type)  # imports the type support rcl needs
        self._lib = _rcl()
        with node.handle:
            self.handle = rclpy_implementation.Subscription(node.handle, msg_type, topic,
                                                            qos.get_c_qos_profile())
        self.topic = self.handle.get_topic_name()  # resolved: under the node's namespace
        self._node = node
        self._lock, self._decode, self._deliver = lock, decode, deliver
        self._buffer = Bytes()
        allocator = self._lib.rcutils_get_default_allocator()
        if self._lib.rcutils_uint8_array_init(ctypes.byref(self._buffer), _INITIAL_CAPACITY,
                                              ctypes.byref(allocator)) != _RCL_RET_OK:
            self.handle.destroy_when_not_in_use()
            raise MemoryError(f"cannot allocate the receive buffer of {topic}")
        self._info = MessageInfo()
        self._index: int | None = None
        node.add_waitable(self)

    def __enter__(self) -> None:
        self.handle.__enter__()

    def __exit__(self, *exc: Any) -> None:
        self.handle.__exit__(*exc)

    def get_num_entities(self) -> NumberOfEntities:
        n = NumberOfEntities()
        n.num_subscriptions = 1
        return n

    def add_to_wait_set(self, wait_set: Any) -> None:
        self._index = wait_set.add_subscription(self.handle)

    def is_ready(self, wait_set: Any) -> bool:
        return self._index is not None and wait_set.is_ready("subscription", self._index)

    def take_data(self) -> list[tuple[bytes, Any]]:
        """Every message waiting: the trusted ones decoded, the foreign ones counted."""
        taken = []
        buf, info, take = self._buffer, self._info, self._lib.rcl_take_serialized_message
        while take(self.handle.pointer, ctypes.byref(buf), ctypes.byref(info),
                   None) == _RCL_RET_OK:
            gid = bytes(info.publisher_gid.data)
            if not self._lock.admit(gid, info.publication_sequence_number):
                continue  # foreign: dropped as bytes, never copied nor decoded
            msg = self._decode(ctypes.string_at(buf.buffer, buf.buffer_length))
            if msg is not None:
                taken.append((gid, msg))
        return taken

    async def execute(self, taken: list[tuple[bytes, Any]]) -> None:
        for gid, msg in taken:
            self._deliver(gid, msg)

    def destroy(self) -> None:
        if self in self._node.waitables:
            self._node.remove_waitable(self)
        self.handle.destroy_when_not_in_use()
        self._lib.rcutils_uint8_array_fini(ctypes.byref(self._buffer))


def destroy_trusted(node: Node) -> None:
    """Free every TrustedSubscription of ``node`` (its ``destroy_node`` does not know them)."""
    for sub in list(_BY_NODE.get(node, [])):
        sub.destroy()
