"""``irmap swap NODE MODEL.onnx``: a running learner node serves another model from its next scan on.

    irmap swap nn learners_onnx/models/nn_plus.onnx
    irmap swap nn candidate.onnx --session demo --timeout 10

The file's bytes travel in the query (``irmap.SwapRequest``), so the node
needs nothing of this machine's filesystem. The node checks the model against
the learner contract first; a refusal comes back with its reason, exits
non-zero, and the old model goes on serving (``docs/protocol.md``, 5.7).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pydantic

from framework import codec
from framework.bus import Bus
from framework.errors import DecodeError, LaunchError, ModelError
from framework.messages import SwapReply, SwapRequest
from framework.sessions import find

#: How long to wait for the node's answer by default (s): it answers between two scans, after checking the model.
DEFAULT_TIMEOUT_S = 30.0

EPILOG = """\
The node answers between two scans: every scan before the takeover seq was
answered by the old model, every one from it on by the new one (the grid's
metrics.json lists each model hash's first_seq and last_seq per stream; the
node's lists its swaps under learners.<node>.swaps). A swap can also be
scheduled in the manifest, in simulated time, for reproducible runs:
  nodes: {nn: {kind: onnx_learner, config: {model: a.onnx, swap: [{at_s: 30, model: b.onnx}]}}}

exit status: 0 swapped; 2 refused (the reason is printed; the old model keeps
serving), no such learner, or no answer in time.
"""


def swap(session: str | None, robot: str, node: str, model: Path, timeout: float) -> tuple[str, SwapReply]:
    """Ask ``node`` to serve ``model``; the session's name and the node's reply (raises IrmapError when refused)."""
    try:
        data = model.read_bytes()
    except OSError as exc:
        raise ModelError(f"{model}: cannot read it ({exc.strerror or exc})", ["check the model path"]) from None
    if not data:
        raise ModelError(f"{model}: the file is empty", ["give an .onnx file written by `irmap train`"])
    try:
        request = SwapRequest(robot=robot, learner=node, name=model.name, model=data)
    except pydantic.ValidationError as exc:
        what = {"learner": f"NODE {node!r}", "robot": f"--robot {robot!r}", "name": f"file name {model.name!r}"}
        raise LaunchError("cannot ask for that swap", [f"{what.get(str(e['loc'][0]), e['loc'][0])}: {e['msg']} "
                                                       f"(node names are lowercase, as in the manifest)"
                                                       for e in exc.errors()]) from None
    payload, _ = codec.encode(request)
    if len(payload) > codec.MAX_PAYLOAD:  # the request as sent: the file and its envelope
        raise ModelError(f"{model}: {len(data)} bytes, more than a message may carry "
                         f"({len(payload)} encoded, at most {codec.MAX_PAYLOAD})")
    entry = find(session)
    with Bus.client(entry.endpoints) as bus:
        replies = bus.query(request.key(entry.session), payload, timeout=timeout)
    for r in replies:
        if r.encoding == "error":
            reason = r.payload.decode(errors="replace").strip().splitlines() or ["(no reason given)"]
            raise ModelError(f"{node} did not swap to {model}", reason)
        try:
            msg = codec.decode(r.payload, r.encoding)
        except DecodeError as exc:
            raise LaunchError(f"undecodable answer from {r.key}", [str(exc)]) from None
        if isinstance(msg, SwapReply) and msg.learner == node:
            return entry.session, msg
    raise LaunchError(f"no answer from learner {node!r} of robot {robot!r} in session {entry.session!r} "
                      f"within {timeout:g} s",
                      ["is it running, and is it an onnx_learner node? (irmap nodes)",
                       "if it is only slow, the swap may still happen: its log and metrics.json say"])


def cmd_swap(args: argparse.Namespace) -> int:
    session, r = swap(args.session, args.robot, args.node, args.model, args.timeout)
    if r.old_hash == r.new_hash:
        print(f"{r.learner}: already serving {r.new_hash} ({args.model.name}); nothing changed")
        return 0
    print(f"{r.learner}: serving {r.new_hash} ({r.model_learner}, {r.feature_set} v{r.feature_version}) "
          f"instead of {r.old_hash} from scan {r.takeover_seq} on")
    print(f"takeover seq {r.takeover_seq}; stored as {r.path} (session {session})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("swap", help="make a running learner node serve another ONNX model (hot swap)",
                       description="Send MODEL.onnx to the onnx_learner node NODE of a running session. The node\n"
                                   "checks it against the learner contract and, if it fits, serves it from its\n"
                                   "next scan on. Prints the takeover seq and both model hashes.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("node", metavar="NODE", help="the learner node's name in the manifest (its stream), e.g. nn")
    p.add_argument("model", metavar="MODEL.onnx", type=Path, help="the model file to serve (read here, sent whole)")
    p.add_argument("--session", help="which session, when several run")
    p.add_argument("--robot", default="k3", help="the robot the learner maps for (default k3)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                   help=f"seconds to wait for the node's answer (default {DEFAULT_TIMEOUT_S:g})")
    p.set_defaults(func=cmd_swap)
