"""A stand-in for :class:`irmap.framework.bus.Bus`: what a ``NodeContext`` calls on it, recorded, no Zenoh.

Node logic is tested without the bus (dora-rs' ``MockNode``): a test builds a
``NodeContext`` on a :class:`FakeBus`, hands it messages with :func:`deliver`
and reads what the node published from ``bus.published``. The real ``Bus`` is
tested over Zenoh in tests/framework/test_bus.py.

Test modules import it as ``from fakebus import FakeBus, deliver``: pytest puts
this folder on ``sys.path`` to import tests/conftest.py.
"""

from __future__ import annotations

import zenoh

from irmap.framework import codec
from irmap.framework.bus import Received
from irmap.framework.errors import IrmapError
from irmap.framework.mapping.robot import DEFAULT_ROBOT, load_robot, robot_file
from irmap.framework.messages import RobotDescriptionMsg


class FakeBus:
    """Records subscriptions, liveliness watches, publications and queries; answers queries from what was served
    on it and, as a session's simulator would, each robot's description.

    ``robots``: robot (the ``robot`` of the scans) -> the shipped description it is answered with
    (``deploy/robots/<name>.yaml``); by default ``k3`` is the Khepera III. An empty dict answers no robot.
    """

    def __init__(self, robots: dict[str, str] | None = None) -> None:
        #: (key expression, callback) per ``subscribe``, in order
        self.subs: list[tuple[str, object]] = []
        #: (key expression, callback) per ``watch``
        self.watches: list[tuple[str, object]] = []
        #: (key, payload, encoding) per ``publish``
        self.published: list[tuple[str, bytes, str]] = []
        #: (key expression, handler) per ``serve``
        self.served: list[tuple[str, object]] = []
        #: the key of every ``query``, in order
        self.queries: list[str] = []
        self.robots = {"k3": DEFAULT_ROBOT} if robots is None else dict(robots)

    def subscribe(self, key, cb) -> None:
        self.subs.append((key, cb))

    def watch(self, pattern, cb) -> None:
        self.watches.append((pattern, cb))

    def publish(self, key, payload, encoding, lossless=True) -> None:
        self.published.append((key, payload, encoding))

    def serve(self, key, handler) -> object:
        self.served.append((key, handler))
        return handler

    def query(self, key, payload=None, timeout=5.0, *, every_reply=False) -> list[Received]:
        """The replies of every handler served under a key expression that intersects ``key`` (an IrmapError
        is an ``error`` reply, as the real bus sends it), then the robot description ``key`` asks for, if any."""
        self.queries.append(key)
        out = []
        for pattern, handler in self.served:
            if zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key)):
                try:
                    out += [Received(k, p, e) for k, p, e in handler(key, payload or b"")]
                except IrmapError as exc:
                    out.append(Received(pattern, str(exc).encode(), "error"))
        parts = key.split("/")  # irmap/<session>/<robot>/description
        if len(parts) == 4 and parts[2] in self.robots and key == RobotDescriptionMsg.key_pattern(
                parts[1], robot=parts[2]):
            path = robot_file(self.robots[parts[2]])
            desc = load_robot(path)
            msg = RobotDescriptionMsg(robot=parts[2], model=desc.name, hash=desc.content_hash, yaml=path.read_text())
            out.append(Received(key, *codec.encode(msg)))
        return out


def deliver(bus: FakeBus, msg, key: str | None = None, session: str = "s") -> None:
    """``msg`` encoded, as the bus thread would hand it to every subscription (each refuses what is not its type);
    ``key`` defaults to the message's own key in ``session``."""
    payload, encoding = codec.encode(msg)
    for _, cb in bus.subs:
        cb(Received(key or msg.key(session), payload, encoding))
