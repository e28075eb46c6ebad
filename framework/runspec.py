"""What the launcher tells one node process, as JSON (``<out>/.run/<node>.json``).

Never the bus credentials: that file lies in the output folder, which others
may read. A node gets them in its environment (``framework.bus.AUTH_ENV``),
set by the launcher for that child only.
"""

from __future__ import annotations

import pydantic


class RunSpec(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(extra="forbid")

    session: str
    name: str
    kind: str
    config: dict
    connect: list[str]
    #: the session's bus: ``zenoh`` or ``zeromq`` (framework/bus.py, TRANSPORTS)
    transport: str = "zenoh"
    #: the bus encrypts on its own (ZeroMQ's CURVE: a zeromq session with an endpoint off loopback)
    encrypt: bool = False
    zenoh_config: str | None = None
    #: the host's TLS files (paths only: framework/tls.py), for a session whose router listens on tls/
    tls: dict[str, str] | None = None
    out_dir: str
    log_level: str = "INFO"
