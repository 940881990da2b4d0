"""MCAP bags that ``ros2 bag play`` (rosbag2 Jazzy), Foxglove, mcap and rosbags all open.

There is no rosbag2 in a pip-installed ROS 2, so epipose writes and reads the files itself.
What makes a bare ``.mcap`` file a rosbag2 bag, and what this module writes accordingly:

- the MCAP profile ``ros2``; one Schema per message type, encoding ``ros2msg``, name
  ``pkg/msg/Type``, data the type's ``.msg`` text followed by every nested type's ``.msg``, each
  preceded by a line of 80 ``=`` and ``MSG: pkg/Type`` (the layout of rosbag2's
  ``LocalMessageDefinitionSource``, which mcap's ROS 2 decoder and rosbags both parse);
- one Channel per topic, message encoding ``cdr``, metadata ``offered_qos_profiles`` (the YAML
  rosbag2 Jazzy writes, metadata version 9: enum names as strings, durations as sec/nsec) so that
  a replay offers what the recorded publishers did, transient local included;
- at close, a Metadata record ``rosbag2`` with ``serialized_metadata`` (the bag's
  metadata.yaml content), from which rosbag2 learns which QoS serialization the file uses.

Recording must survive a kill: messages go into zstd chunks of about ``chunk_size`` bytes that
are written straight to the operating system when complete (no user-space buffer), and
:meth:`BagWriter.flush` closes the chunk in progress. A file cut off anywhere keeps every complete
chunk readable; :class:`BagReader` yields those messages and then reports where the file ends.

Reading never needs the summary section: messages come from one sequential pass in file order
(the order they were recorded in), so a truncated file reads exactly like a complete one up to
the damage. A topic whose type has no Python message package here is an error naming the type
(:class:`BagError`, kind ``"unknown_type"``) before anything is read; ``raw=True`` or a ``topics``
selection without that topic reads the re

The package: :mod:`.records` (errors, records, the format's constants), :mod:`.qos` (offered QoS
as YAML), :mod:`.schemas` (type names, classes, definitions), :mod:`.writer`, :mod:`.reader` and
:mod:`.info` (``epipose bag info``).
"""

from .info import describe_bag
from .offered_qos import OfferedQoS, qos_profiles_from_yaml, qos_profiles_to_yaml
from .reader import BagReader
from .records import DEFAULT_CHUNK_SIZE, BagError, BagMessage, TopicInfo
from .schemas import message_class, message_definition, message_type_name, normalize_type_name
from .writer import BagWriter

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "OfferedQoS",
    "TopicInfo",
    "describe_bag",
    "message_class",
    "message_definition",
    "message_type_name",
    "normalize_type_name",
    "qos_profiles_from_yaml",
    "qos_profiles_to_yaml",
]
