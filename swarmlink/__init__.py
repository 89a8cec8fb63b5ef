"""swarmlink: a typed, DDS-style peer-to-peer pub/sub layer on Zenoh.

The only package that imports ``zenoh``. Open a :class:`Session` from a
:class:`LinkConfig`, build keys with ``session.keys``, publish and subscribe typed
messages from :mod:`swarmlink.messages` under a QoS profile from :mod:`swarmlink.qos`.
"""

from swarmlink.codec import DecodeError, Header
from swarmlink.config import LinkConfig, LinkConfigError, loopback
from swarmlink.keys import Keys
from swarmlink.qos import COMMAND, EVENT, STATE, QoS
from swarmlink.session import CellPublisher, Membership, Publisher, Received, Session, Subscription

__all__ = [
    "COMMAND", "EVENT", "STATE", "CellPublisher", "DecodeError", "Header", "Keys", "LinkConfig", "LinkConfigError",
    "Membership", "Publisher", "QoS", "Received", "Session", "Subscription", "loopback",
]
