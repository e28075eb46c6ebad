"""``irmap swap NODE MODEL.onnx``: a running learner node serves another model from its next scan on.

    irmap swap nn learners_onnx/models/nn_plus.onnx
    irmap swap nn candidate.onnx --session demo --timeout 10
    irmap swap nn candidate.onnx --no-commit        # prepare only: prints the token
    irmap swap nn --commit 3f9c0a5e7d21b864         # commit it (again: a commit is idempotent)

Two steps (``docs/protocol.md``, 5.7 and 5.8). *Prepare*: the file's bytes
travel in a ``SwapRequest`` query, so the node needs nothing of this
machine's filesystem; the node stores the file, checks it against the learner
contract and times one scan's step against its ``max_step_ms``, and answers a
token. *Commit*: the node serves the model from its next scan on and answers
the takeover seq. A refusal comes back with its reason and the old model goes
on serving. What this command prints is what the node did: a commit whose
answer does not come in time is asked again (the node answers a commit it
already made with the same takeover seq), and if no answer ever comes the
command says it could not find out, with how to ask again.
"""

from __future__ import annotations

import argparse
import stat
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pydantic

from irmap.framework import codec, progress
from irmap.framework.bus import Bus, Received
from irmap.framework.errors import DecodeError, ExitCode, LaunchError, ModelError
from irmap.framework.messages import DEFAULT_ROBOT_ID, Message, SwapCommit, SwapPrepared, SwapReply, SwapRequest
from irmap.learners_onnx.contract import MAX_MODEL_BYTES

#: How long to wait for each answer by default (s): the node answers between two scans, after checking the model.
DEFAULT_TIMEOUT_S = 30.0
#: How many times a commit is asked before giving up (asking again is safe: a commit is idempotent).
COMMIT_TRIES = 3
#: The error reply Zenoh 1.x makes up itself when a query times out (no replier): not a refusal by the node.
ZENOH_TIMEOUT = b"Timeout"

EPILOG = f"""\
The node answers between two scans: every scan before the takeover seq was
answered by the old model, every one from it on by the new one (the grid's
metrics.json lists each model hash's first_seq and last_seq per stream; the
node's lists its swaps, with their tokens, under learners.<node>.swaps). A
swap can also be scheduled in the manifest, in simulated time, for
reproducible runs:
  nodes: {{nn: {{kind: onnx_learner, config: {{model: a.onnx, swap: [{{at_s: 30, model: b.onnx}}]}}}}}}

Limits: a file over --max-bytes (default {MAX_MODEL_BYTES}, 16 MiB) is refused
here before it is read; the node refuses one over its max_model_bytes, and one
whose step is over its max_step_ms (the reply gives both figures).

exit status:
  {ExitCode.OK:d}  swapped, already serving it, or prepared (--no-commit)
  {ExitCode.USAGE:d}  bad input (a file over --max-bytes, no MODEL.onnx nor --commit TOKEN), or no answer
     from NODE before anything was committed (no such learner?): nothing changed
  {ExitCode.LOST:d}  the commit got no answer {COMMIT_TRIES} times: the node may have switched or not
     (ask again with --commit TOKEN)
  {ExitCode.REFUSED:d}  the node refused (the model does not fit its contract or its max_step_ms, the token
     expired or is unknown): nothing changed, the reason is printed

examples:
  irmap swap nn learners_onnx/models/nn_plus.onnx
  irmap swap nn candidate.onnx --no-commit      # then: irmap swap nn --commit TOKEN
"""


class SwapUnknown(LaunchError):
    """The commit was sent and never answered: the node may serve the new model or the old one."""

    exit_code = ExitCode.LOST


@dataclass
class Outcome:
    session: str
    #: the node's answer to the prepare (None when committing a token prepared before)
    prepared: SwapPrepared | None
    #: its answer to the commit (None: prepared only)
    reply: SwapReply | None
    #: how many times the commit was asked before its answer came (1: in time)
    asks: int = 0


def read_model(model: Path, max_bytes: int) -> bytes:
    """The file's bytes; its size is checked before a byte of it is read."""
    try:
        st = model.stat()
    except OSError as exc:
        raise ModelError(f"{model}: cannot read it ({exc.strerror or exc})", ["check the model path"]) from None
    if not stat.S_ISREG(st.st_mode):
        raise ModelError(f"{model}: not a file", ["give an .onnx file written by `irmap train`"])

    def too_big(size: int) -> ModelError:
        return ModelError(f"{model}: {size} bytes, over the limit of {max_bytes} bytes; nothing was read or sent",
                          [f"the limit is --max-bytes (default {MAX_MODEL_BYTES}, 16 MiB); the node has its own, "
                           f"max_model_bytes in its config (the same default): raise both to swap a bigger model"])

    if st.st_size > max_bytes:
        raise too_big(st.st_size)
    try:
        with model.open("rb") as f:
            data = f.read(max_bytes + 1)  # at most: the file may have grown since
    except OSError as exc:
        raise ModelError(f"{model}: cannot read it ({exc.strerror or exc})", ["check the model path"]) from None
    if len(data) > max_bytes:
        raise too_big(len(data))
    if not data:
        raise ModelError(f"{model}: the file is empty", ["give an .onnx file written by `irmap train`"])
    return data


def _message(cls: type[Message], **fields) -> Message:
    try:
        return cls(**fields)
    except pydantic.ValidationError as exc:
        what = {"learner": f"NODE {fields.get('learner')!r}", "robot": f"--robot {fields.get('robot')!r}",
                "name": f"file name {fields.get('name')!r}", "token": f"--commit {fields.get('token')!r}"}
        raise LaunchError("cannot ask for that swap", [f"{what.get(str(e['loc'][0]), e['loc'][0])}: {e['msg']} "
                                                       f"(node names are lowercase, as in the manifest; a token is "
                                                       f"the 16 hex digits irmap swap printed)"
                                                       for e in exc.errors()]) from None


def _answer(replies: list[Received], cls: type[Message], node: str, refused: str) -> Message | None:
    """The node's answer among ``replies``; an error reply raises ModelError(refused, its reason), exit code 4."""
    for r in replies:
        if r.encoding == "error" and r.payload == ZENOH_TIMEOUT:
            continue  # Zenoh's own, not the node's: no answer came in time, which says nothing of what it did
        if r.encoding == "error":
            raise ModelError(refused, r.payload.decode(errors="replace").strip().splitlines() or ["(no reason given)"],
                             exit_code=ExitCode.REFUSED)
        try:
            msg = codec.decode(r.payload, r.encoding)
        except DecodeError as exc:
            raise LaunchError(f"undecodable answer from {r.key}", [str(exc)]) from None
        if isinstance(msg, cls) and msg.learner == node:
            return msg
    return None


def swap(session: str | None, robot: str, node: str, model: Path | None, timeout: float, *,
         token: str | None = None, commit: bool = True, max_bytes: int = MAX_MODEL_BYTES,
         say: Callable[[str], None] | None = None) -> Outcome:
    """Prepare ``model`` on ``node`` and (``commit``) commit it; or, with ``token``, commit what was prepared so.

    Raises IrmapError when nothing changed (refused: exit code 4; no answer to the prepare: 2) and
    :class:`SwapUnknown` (3) when the commit was never answered. ``say`` gets the progress lines.
    """
    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    request = payload = None
    if model is not None:
        data = read_model(model, max_bytes)
        request = _message(SwapRequest, robot=robot, learner=node, name=model.name, model=data)
        payload, _ = codec.encode(request)
        if len(payload) > codec.MAX_PAYLOAD:  # the request as sent: the file and its envelope
            raise ModelError(f"{model}: {len(data)} bytes, more than a message may carry "
                             f"({len(payload)} encoded, at most {codec.MAX_PAYLOAD})")
    elif token is not None:
        _message(SwapCommit, robot=robot, learner=node, token=token)
    else:
        raise LaunchError("irmap swap: nothing to do", ["give MODEL.onnx, or --commit TOKEN"])
    what = model.name if model is not None else f"the model prepared as {token}"
    from irmap.framework.cli import session_client

    bus, entry = session_client(session)
    with bus:
        prepared = None
        if request is not None:
            replies = bus.query(request.key(entry.session), payload, timeout=timeout)
            prepared = _answer(replies, SwapPrepared, node, f"{node} did not swap to {model}")
            if prepared is None:
                raise LaunchError(f"no answer from learner {node!r} of robot {robot!r} in session "
                                  f"{entry.session!r} within {timeout:g} s; nothing was committed",
                                  ["is it running, and is it an onnx_learner node? (irmap nodes)",
                                   "it goes on serving its model: a swap it prepared and nobody commits expires"])
            token = prepared.token
            say(f"{node}: prepared {prepared.new_hash} ({prepared.model_learner}, {prepared.feature_set} "
                f"v{prepared.feature_version}; step {prepared.step_ms:.3g} ms, max_step_ms {prepared.max_step_ms:g}) "
                f"as token {token}")
            if not commit:
                return Outcome(entry.session, prepared, None)
        reply, asks = _commit(bus, entry.session, robot, node, token, timeout, what, say)
    return Outcome(entry.session, prepared, reply, asks)


def _commit(bus: Bus, session: str, robot: str, node: str, token: str, timeout: float, what: str,
            say: Callable[[str], None]) -> tuple[SwapReply, int]:
    """Ask for the commit until it is answered (the same answer however often it is asked), COMMIT_TRIES times."""
    request = SwapCommit(robot=robot, learner=node, token=token)
    payload, _ = codec.encode(request)
    for ask in range(1, COMMIT_TRIES + 1):
        if ask > 1:  # a node that is restarting has no queryable, and no queryable answers at once: wait it out
            time.sleep(max(0.0, asked + timeout - time.monotonic()))
        asked = time.monotonic()
        replies = bus.query(request.key(session), payload, timeout=timeout)
        try:
            reply = _answer(replies, SwapReply, node, f"{node} did not swap to {what} (token {token})")
        except LaunchError as exc:  # an answer, but not one to read: it says nothing of what the node did
            say(f"irmap swap: {exc}")
            reply = None
        if reply is not None:
            return reply, ask
        if ask < COMMIT_TRIES:
            say(f"irmap swap: no answer to the commit of token {token} within {timeout:g} s; asking again "
                f"({ask + 1}/{COMMIT_TRIES}; a commit is idempotent)")
    raise SwapUnknown(f"could not find out whether {node} serves {what}: the commit of token {token} got no answer "
                      f"within {timeout:g} s, {COMMIT_TRIES} times; it may have switched or not",
                      [f"ask again: irmap swap {node} --commit {token} --session {session} (it answers the takeover "
                       f"seq if the swap happened, makes it happen if the token is still prepared, and says so if "
                       f"it expired)",
                       f"or, once the session ends, look for token {token} in learners.{node}.swaps of its "
                       f"metrics.json"])


def cmd_swap(args: argparse.Namespace) -> int:
    if (args.model is None) == (args.commit is None):
        raise LaunchError("irmap swap: give MODEL.onnx or --commit TOKEN, not both and not neither",
                          ["irmap swap NODE MODEL.onnx prepares and commits; --commit TOKEN commits a token "
                           "printed by irmap swap --no-commit (or asks again for one whose answer did not come)"])
    if args.no_commit and args.model is None:
        raise LaunchError("irmap swap: --no-commit needs MODEL.onnx", ["it prepares MODEL.onnx and prints its token"])
    out = swap(args.session, args.robot, args.node, args.model, args.timeout, token=args.commit,
               commit=not args.no_commit, max_bytes=args.max_bytes,
               say=lambda line: progress.info(line, quiet=args.quiet))
    p, r = out.prepared, out.reply
    if r is None:
        print(f"{p.learner}: prepared {p.new_hash} as token {p.token}; nothing changes until it is committed, "
              f"within {p.ttl_s:g} s:")
        print(f"  irmap swap {p.learner} --commit {p.token} --session {out.session}")
        return 0
    late = "" if out.asks == 1 else f" (answered when the commit was asked the {_ORDINAL[out.asks]} time)"
    if r.old_hash == r.new_hash:
        print(f"{r.learner}: already serving {r.new_hash}; nothing changed{late}")
        return 0
    print(f"{r.learner}: serving {r.new_hash} ({r.model_learner}, {r.feature_set} v{r.feature_version}) "
          f"instead of {r.old_hash} from scan {r.takeover_seq} on{late}")
    print(f"takeover seq {r.takeover_seq}; token {r.token}; stored as {r.path} (session {out.session})")
    return 0


_ORDINAL = {2: "second", 3: "third", 4: "fourth", 5: "fifth"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("swap", help="make a running learner node serve another ONNX model (hot swap)",
                       description="Send MODEL.onnx to the onnx_learner node NODE of a running session. The node\n"
                                   "checks it against the learner contract and times it (prepare), then serves\n"
                                   "it from its next scan on (commit). Prints the takeover seq and both hashes.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("node", metavar="NODE", help="the learner node's name in the manifest (its stream), e.g. nn")
    p.add_argument("model", metavar="MODEL.onnx", type=Path, nargs="?",
                   help="the model file to serve (read here, sent whole)")
    p.add_argument("--commit", metavar="TOKEN", help="commit the swap prepared as TOKEN instead (safe to repeat)")
    p.add_argument("--no-commit", action="store_true", help="prepare MODEL.onnx only and print its token")
    p.add_argument("--max-bytes", type=int, default=MAX_MODEL_BYTES, metavar="N",
                   help=f"refuse a file over N bytes without reading it (default {MAX_MODEL_BYTES}, 16 MiB)")
    p.add_argument("--session", help="which session, when several run")
    p.add_argument("--robot", default=DEFAULT_ROBOT_ID, help=f"the robot the learner maps for (default {DEFAULT_ROBOT_ID})")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                   help=f"seconds to wait for each answer of the node (default {DEFAULT_TIMEOUT_S:g})")
    p.set_defaults(func=cmd_swap)
