"""ROS-free reading and writing of bags in rosbag2's MCAP form."""

from .arrays import (
    BagArrays,
    TopicArrays,
    decoded_messages,
    decoder_for,
    read_arrays,
    reader_arrays,
)
from .errors import (
    BagClosedError,
    BagDamagedError,
    BagError,
    BagExistsError,
    BagFormatError,
    BagNotFoundError,
    TopicNotFoundError,
    UnknownMessageTypeError,
)
from .qos import QosProfile, offered_qos_profiles_yaml, parse_offered_qos_profiles
from .reader import BagReader, ChannelInfo, RawMessage, ReadReport, bag_topics
from .schema import field_units, message_definition, schema_name, type_description_hash
from .writer import COMPRESSIONS, BagWriter, TopicSummary, WriteSummary

__all__ = [
    "COMPRESSIONS",
    "BagArrays",
    "BagClosedError",
    "BagDamagedError",
    "BagError",
    "BagExistsError",
    "BagFormatError",
    "BagNotFoundError",
    "BagReader",
    "BagWriter",
    "ChannelInfo",
    "QosProfile",
    "RawMessage",
    "ReadReport",
    "TopicArrays",
    "TopicNotFoundError",
    "TopicSummary",
    "UnknownMessageTypeError",
    "WriteSummary",
    "bag_topics",
    "decoded_messages",
    "decoder_for",
    "field_units",
    "message_definition",
    "offered_qos_profiles_yaml",
    "parse_offered_qos_profiles",
    "read_arrays",
    "reader_arrays",
    "schema_name",
    "type_description_hash",
]
