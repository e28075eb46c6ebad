"""The models an ``onnx_learner`` serves over a run: which one answers each scan, swaps, and their state file.

**Hot swap, in two steps** (``irmap swap``, :mod:`plugins.swap_cli`;
``docs/protocol.md`` 5.7, 5.8). *Prepare* (``SwapRequest`` on
``<robot>/swap/<node>/prepare``): a file over ``max_model_bytes`` is refused
before it is stored; else it is stored as ``<out>/models/<node>/<hash>.onnx``,
checked against the contract and timed (:func:`~learners_onnx.contract.step_ms`,
one scan's step against ``max_step_ms``), and the answer is a token; nothing
changes. *Commit* (``SwapCommit`` on ``.../commit``): the node serves the
prepared model from the next scan on and answers the takeover seq. A commit
is idempotent: asked again, it gives the same answer, so a requester whose
answer came late asks again and learns the truth. A token not committed
within ``prepare_ttl_s`` expires. A refusal is an error reply saying why;
the old model goes on. Both queries are answered in the node thread, between
two scans, so every scan is answered by exactly one model. ``swap:`` in the
config schedules swaps in *simulated* time: each model takes over at the
first scan whose ``t`` is ``>= at_s``, so a manifest and seed give the same
map on any machine; every scheduled model is checked and timed when the node
starts, so a bad one fails the node before it is alive. A scheduled swap
happens at its time whatever was swapped in by query before it.

**The model in service survives a restart.** The history of the run's
models, each with the seq it took over at (the manifest's at 0, then every
swap: ``learners.<node>.swaps`` in ``metrics.json``), is written to
``<out>/state/<node>/learner.json`` (:mod:`framework.statefile`) whenever it
changes. The launcher empties ``<out>/state/`` when a run starts, so a
process that finds the file was restarted within the run: it reads the
history back and answers every scan with the model the history gives for
that scan's seq, so the scans it answered before it died and is given again
are answered as they were. The file also holds a *horizon*, written
:data:`HORIZON_SCANS` scans ahead of the scans answered: the previous process
answered none at or past it, so a commit after a restart takes over at the
horizon at the earliest and never changes the model of a scan answered
before. Prepared swaps do not survive a restart (their tokens are then
unknown: nothing was committed with them).
"""

from __future__ import annotations

import bisect
import collections
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from irmap.framework import codec
from irmap.framework.errors import ModelError
from irmap.framework.messages import Scan, SwapCommit, SwapPrepared, SwapReply, SwapRequest
from irmap.framework.statefile import node_state_dir, read_json, write_atomic, write_json
from irmap.learners_onnx.contract import MAX_MODEL_BYTES
from irmap.learners_onnx.ism import IsmParams
from irmap.framework.mapping.robot import STEP_S

if TYPE_CHECKING:
    from irmap.framework.node import NodeContext
    from irmap.learners_onnx.contract import ServedModel

#: Prepared swaps held at once (each holds a loaded model).
MAX_PREPARED = 4
#: The horizon in the state file runs this many scans ahead of the last scan answered (one small write
#: per 100 scans: writing the last seq at every scan would cost 0.15 ms of a 0.5 ms step).
HORIZON_SCANS = 100
#: Models kept loaded besides the one in service, for scans answered again after a restart.
_KEEP_LOADED = 3
#: Expired tokens remembered, to tell a late commit "expired" rather than "unknown".
_KEEP_EXPIRED = 64
STATE_FILE = "learner.json"


class Turn(BaseModel):
    """One entry of the history: model ``hash`` answers every scan from ``seq`` on, up to the next turn's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seq: Annotated[int, Field(ge=0)]
    hash: str
    path: str
    #: "manifest" (the first turn), "query" (a commit) or "schedule" (the config's ``swap:``)
    source: Literal["manifest", "query", "schedule"]
    #: the hash it replaced (None for the first turn)
    replaced: str | None = None
    #: the commit's token (query turns only)
    token: str | None = None
    learner: str
    feature_set: str
    feature_version: int


class _State(BaseModel):
    """What ``<out>/state/<node>/learner.json`` holds."""

    model_config = ConfigDict(extra="forbid")

    version: Literal[1] = 1
    #: the model in service (the last turn's), for whoever reads the file
    model: dict[str, str]
    history: Annotated[list[Turn], Field(min_length=1)]
    #: index of the next ``swap:`` entry not yet taken
    next_scheduled: Annotated[int, Field(ge=0)]
    #: the process that wrote it answered no scan at or past this seq
    horizon: Annotated[int, Field(ge=0)]
    swaps_refused: Annotated[int, Field(ge=0)] = 0
    swaps_expired: Annotated[int, Field(ge=0)] = 0


@dataclass
class Serving:
    """A loaded model with the log-odds parameters the node serves it with."""

    model: ServedModel
    prior: float | None
    ism: IsmParams


@dataclass
class _Prepared:
    serving: Serving
    name: str
    expires_at: float  # time.monotonic()


class ModelHistory:
    """Which model answers which scan over the run, the two steps of a swap by query, the schedule, the state file.

    Used in the node thread only (scans and query handlers alike), so it takes no lock.
    ``serving_of`` gives a loaded model the log-odds parameters the node's config serves it with.
    """

    def __init__(self, ctx: NodeContext, config: Any, first: ServedModel,
                 serving_of: Callable[[ServedModel], Serving]):
        self.ctx, self.config, self._serving_of = ctx, config, serving_of
        self._models_dir = ctx.out_dir / "models" / ctx.name
        self._state_path = node_state_dir(ctx.out_dir, ctx.name) / STATE_FILE
        state = self._read_state()
        # timed once per run: a restarted process must not fail over a busy moment of this machine
        self.schedule = self._load_schedule(timed=state is None)
        self._loaded: collections.OrderedDict[str, Serving] = collections.OrderedDict()
        self._prepared: dict[str, _Prepared] = {}
        self._expired: collections.OrderedDict[str, str] = collections.OrderedDict()  # token -> what it was
        self._noop: dict[str, SwapReply] = {}  # commits of the model already in service
        self.seen = -1  # the highest seq answered by this process
        self._floor = 0  # no commit takes over before it (the horizon of the previous process)
        if state is None:
            if ctx.restart:
                ctx.log.warning("restarted, but %s is not there: serving the manifest's model", self._state_path)
            self._keep(serving_of(first))
            self.history = [self._turn(first, 0, "manifest", None, None)]
            self._next_swap = self._horizon = 0
            self.swaps_refused = self.swaps_expired = 0
        else:
            self._restore(state)
        self._seqs = [t.seq for t in self.history]
        self._save()

    # -- what the node asks ----------------------------------------------------------------------------------
    def key(self, cls) -> str:
        return cls.key_pattern(self.ctx.session, robot=self.config.robot, learner=self.ctx.name)

    @property
    def current(self) -> Serving:
        """The model that answers new scans."""
        return self._serving_for(self.history[-1])

    def for_scan(self, scan: Scan) -> Serving:
        """The model that answers ``scan``: the schedule's turn, if one is due, then the history's."""
        if scan.seq > self.seen:  # new ground: a scan answered again after a restart keeps its turn
            while self._next_swap < len(self.schedule) and scan.t >= self.schedule[self._next_swap][0]:
                model = self.schedule[self._next_swap][1]
                self._next_swap += 1
                self._take(self._serving_of(model), scan.seq, "schedule", None)
            self.seen = scan.seq
        if scan.seq >= self._horizon:
            self._horizon = scan.seq + HORIZON_SCANS
            self._save()
        if self._prepared:
            self._expire()
        return self._serving_for(self._turn_for(scan.seq))

    def swaps(self) -> list[dict]:
        """Every turn of the run after the first (those of a previous process of the node included)."""
        return [{"seq": t.seq, "from": t.replaced, "to": t.hash, "path": t.path, "source": t.source,
                 "token": t.token} for t in self.history[1:]]

    def time_step(self, model: ServedModel) -> float:
        """One scan's step of ``model`` in ms (learners_onnx.contract.step_ms); a ModelError when over budget."""
        from irmap.learners_onnx.contract import step_ms

        cfg = self.config
        ms, rows = step_ms(model, cfg.resolution, give_up_ms=max(20 * cfg.max_step_ms, 100.0))
        if ms > cfg.max_step_ms:
            raise ModelError(f"{model.path}: too slow to serve", [
                f"one scan's step (features + inference on the {rows} cells in range of a test scan) takes "
                f"{ms:.3g} ms, over max_step_ms {cfg.max_step_ms:g} ms: a scan comes every {STEP_S * 1e3:g} ms "
                f"of simulated time and the whole run waits for its slowest learner",
                f"serve a smaller or faster model, or raise nodes.{self.ctx.name}.config.max_step_ms in the "
                f"manifest if the run may go that much slower"])
        return ms

    # -- the schedule, the history and its file -----------------------------------------------------------------
    def _load_schedule(self, timed: bool) -> list[tuple[float, ServedModel]]:
        """Every scheduled model, loaded, checked and (``timed``) timed now; one ModelError listing all that fail."""
        from irmap.learners_onnx.contract import load_model

        cfg = self.config
        out, problems = [], []
        for i, entry in enumerate(cfg.swap):
            try:
                model = load_model(entry.model, resolution=cfg.resolution)
                if timed:
                    self.time_step(model)
                out.append((entry.at_s, model))
            except ModelError as exc:
                problems += [f"swap[{i}] (at_s {entry.at_s:g}): {exc.headline}", *(f"  {p}" for p in exc.problems)]
        if problems:
            raise ModelError(f"{self.ctx.name}: the swap schedule names models that cannot be served", problems)
        return out

    def _read_state(self) -> _State | None:
        """The previous process's state (a restart within the run), or None."""
        raw = read_json(self._state_path)
        fix = "delete it to start from the manifest's model (the swaps of this run are then forgotten)"
        if raw is None:
            if self._state_path.exists():
                raise ModelError(f"{self._state_path}: the state of {self.ctx.name} is not JSON", [fix])
            return None
        try:
            return _State.model_validate(raw)
        except ValidationError as exc:
            raise ModelError(f"{self._state_path}: not the state of an onnx_learner",
                             [*(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()), fix]) from None

    def _restore(self, state: _State) -> None:
        from irmap.learners_onnx.contract import file_hash

        problems = []
        for t in state.history:
            try:
                ok = file_hash(Path(t.path).read_bytes()) == t.hash
            except OSError as exc:
                problems.append(f"{t.path} (hash {t.hash}, from scan {t.seq}): cannot read it ({exc.strerror})")
                continue
            if not ok:
                problems.append(f"{t.path} (hash {t.hash}, from scan {t.seq}): the file changed since")
        if state.next_scheduled > len(self.schedule):
            problems.append(f"next_scheduled is {state.next_scheduled}, the config has {len(self.schedule)} swaps")
        if problems:
            raise ModelError(f"{self._state_path}: {self.ctx.name} cannot serve the models its state names",
                             [*problems, "the files of a run must stay while it runs: start the session again"])
        self.history = list(state.history)
        self._next_swap, self._floor = state.next_scheduled, state.horizon
        self._horizon = state.horizon
        self.swaps_refused, self.swaps_expired = state.swaps_refused, state.swaps_expired
        self._keep(self._serving_for(self.history[-1]))
        kept = {Path(t.path) for t in self.history}
        for f in self._models_dir.glob("*.onnx"):  # prepared by the dead process and never committed
            if f not in kept:
                f.unlink(missing_ok=True)
        cur = self.history[-1]
        self.ctx.log.info("restored %s: serving %s (hash %s) since scan %d, %d swaps; a commit takes over at "
                          "scan %d at the earliest", self._state_path, cur.path, cur.hash, cur.seq,
                          len(self.history) - 1, self._floor)

    def _save(self) -> None:
        cur = self.history[-1]
        write_json(self._state_path, _State(
            model={"hash": cur.hash, "path": cur.path}, history=self.history, next_scheduled=self._next_swap,
            horizon=self._horizon, swaps_refused=self.swaps_refused, swaps_expired=self.swaps_expired,
        ).model_dump(mode="json"))

    @staticmethod
    def _turn(m: ServedModel, seq: int, source: str, replaced: str | None, token: str | None) -> Turn:
        return Turn(seq=seq, hash=m.hash, path=str(m.path), source=source, replaced=replaced, token=token,
                    learner=m.learner, feature_set=m.feature_set.name, feature_version=m.feature_set.version)

    def _turn_for(self, seq: int) -> Turn:
        """The turn in service for scan ``seq``: the last one taken at or before it."""
        return self.history[max(bisect.bisect_right(self._seqs, seq) - 1, 0)]

    def _keep(self, s: Serving) -> None:
        """Keep ``s`` loaded; unload the least recently used beyond _KEEP_LOADED others."""
        self._loaded[s.model.hash] = s
        self._loaded.move_to_end(s.model.hash)
        current = self.history[-1].hash if hasattr(self, "history") else s.model.hash
        for h in list(self._loaded):
            if len(self._loaded) <= _KEEP_LOADED + 1:
                break
            if h != current:
                del self._loaded[h]

    def _serving_for(self, turn: Turn) -> Serving:
        from irmap.learners_onnx.contract import load_model

        s = self._loaded.get(turn.hash)
        if s is None:  # a scan answered again after a restart, by a model since replaced
            model = load_model(turn.path, resolution=self.config.resolution)
            if model.hash != turn.hash:
                raise ModelError(f"{turn.path}: hash {model.hash}, not the {turn.hash} that served from scan "
                                 f"{turn.seq}", ["the files of a run must stay while it runs"])
            s = self._serving_of(model)
        self._keep(s)
        return s

    def _take(self, s: Serving, seq: int, source: str, token: str | None) -> Turn:
        """Serve ``s`` from scan ``seq`` on (between two scans); the state file says so before any scan uses it."""
        replaced = self._turn_for(seq).hash
        turn = self._turn(s.model, seq, source, replaced, token)
        i = bisect.bisect_right(self._seqs, seq)
        self.history.insert(i, turn)
        self._seqs.insert(i, seq)
        self._keep(s)
        self._save()
        m = s.model
        self.ctx.log.info("swap (%s): from scan %d, %s (hash %s, %s on %s v%d) replaces hash %s", source, seq,
                          m.path, m.hash, m.learner, m.feature_set.name, m.feature_set.version, replaced)
        return turn

    # -- the two steps of a swap by query (docs/protocol.md, 5.7 and 5.8) -------------------------------------
    def _refusal(self, headline: str, problems: list[str]) -> ModelError:
        self.swaps_refused += 1
        self._save()
        refusal = ModelError(headline, problems)
        self.ctx.log.warning("%s", refusal)
        return refusal

    def _discard(self, path: Path) -> None:
        """Delete a stored file no turn and no prepared swap names (its name would only mislead)."""
        named = {Path(t.path) for t in self.history} | {Path(p.serving.model.path) for p in self._prepared.values()}
        if path.parent == self._models_dir and path not in named:
            path.unlink(missing_ok=True)

    def _expire(self) -> None:
        now, gone = time.monotonic(), []
        for token, p in list(self._prepared.items()):
            if now >= p.expires_at:
                del self._prepared[token]
                gone.append(token)
                self._expired[token] = f"{p.name}, hash {p.serving.model.hash}"
                self._discard(Path(p.serving.model.path))
        while len(self._expired) > _KEEP_EXPIRED:
            self._expired.popitem(last=False)
        if gone:
            self.swaps_expired += len(gone)
            self._save()
            self.ctx.log.warning("prepared swaps %s expired: not committed within prepare_ttl_s %g s",
                                 ", ".join(gone), self.config.prepare_ttl_s)

    def prepare(self, key: str, payload: bytes) -> list[SwapPrepared]:
        """Step 1: store, check and time the model sent; a token to commit it. A refusal raises (an error reply)."""
        from irmap.learners_onnx.contract import file_hash, load_model

        cfg, name = self.config, self.ctx.name
        req = codec.decode_as(SwapRequest, payload)  # DecodeError: the reply says what is wrong with it
        if req.key(self.ctx.session) != self.key(SwapRequest):
            return []  # a wildcard query meant for another learner
        self._expire()
        cur, size = self.history[-1], len(req.model)
        goes_on = f"it goes on serving {cur.hash} ({Path(cur.path).name})"
        if size > cfg.max_model_bytes:
            raise self._refusal(
                f"{name} refused {req.name} ({size} bytes): over max_model_bytes {cfg.max_model_bytes}, nothing "
                f"was stored; {goes_on}", [f"raise nodes.{name}.config.max_model_bytes in the manifest to take "
                                           f"bigger files (default {MAX_MODEL_BYTES}, 16 MiB)"])
        digest = file_hash(req.model)
        head = f"{name} refused {req.name} ({size} bytes, hash {digest})"
        if len(self._prepared) >= MAX_PREPARED:
            raise self._refusal(f"{head}: {len(self._prepared)} swaps are prepared and not committed; {goes_on}",
                                [f"commit them, or wait for them to expire (prepare_ttl_s {cfg.prepare_ttl_s:g} s)"])
        with self.ctx.no_hang_check():  # loading and timing a model takes a while on purpose
            s = self._loaded.get(digest)
            path = Path(s.model.path) if s is not None else self._models_dir / f"{digest}.onnx"
            if s is None:
                path.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(path, req.model)
                try:
                    s = self._serving_of(load_model(path, resolution=cfg.resolution))
                except ModelError as exc:
                    self._discard(path)
                    raise self._refusal(f"{head}: not a usable irmap model; {goes_on}", exc.problems) from None
            try:
                ms = self.time_step(s.model)
            except ModelError as exc:
                self._discard(path)
                raise self._refusal(f"{head}: too slow to serve; {goes_on}", exc.problems) from None
        token = secrets.token_hex(8)
        self._prepared[token] = _Prepared(s, req.name, time.monotonic() + cfg.prepare_ttl_s)
        m = s.model
        self.ctx.log.info("prepared %s as token %s: %s (hash %s), step %.3g ms of max_step_ms %g", req.name, token,
                          path, m.hash, ms, cfg.max_step_ms)
        return [SwapPrepared(robot=cfg.robot, learner=name, token=token, ttl_s=cfg.prepare_ttl_s,
                             serving_hash=cur.hash, new_hash=m.hash, model_learner=m.learner,
                             feature_set=m.feature_set.name, feature_version=m.feature_set.version, step_ms=ms,
                             max_step_ms=cfg.max_step_ms, path=str(m.path))]

    def _reply(self, t: Turn, old_hash: str) -> SwapReply:
        return SwapReply(robot=self.config.robot, learner=self.ctx.name, token=t.token, takeover_seq=t.seq,
                         old_hash=old_hash, new_hash=t.hash, model_learner=t.learner, feature_set=t.feature_set,
                         feature_version=t.feature_version, path=t.path)

    def commit(self, key: str, payload: bytes) -> list[SwapReply]:
        """Step 2: serve the model prepared as the token from the next scan on. Asked again, the same answer."""
        cfg, name = self.config, self.ctx.name
        req = codec.decode_as(SwapCommit, payload)
        if req.key(self.ctx.session) != self.key(SwapCommit):
            return []
        for t in self.history:
            if t.token == req.token:  # committed before (its answer may have come too late): the same answer
                return [self._reply(t, t.replaced)]
        if req.token in self._noop:
            return [self._noop[req.token]]
        self._expire()
        cur = self.history[-1]
        p = self._prepared.pop(req.token, None)
        if p is None:
            nothing = f"nothing changed, it serves {cur.hash} ({Path(cur.path).name})"
            if req.token in self._expired:
                raise ModelError(f"{name}: the swap prepared as token {req.token} ({self._expired[req.token]}) "
                                 f"expired: it was not committed within prepare_ttl_s {cfg.prepare_ttl_s:g} s; "
                                 f"{nothing}", ["prepare it again"])
            raise ModelError(f"{name}: no swap is prepared as token {req.token}; {nothing}",
                             ["a node forgets what it prepared when it restarts: prepare it again"])
        # a restarted process may be answering again scans its previous one answered: none of them changes
        seq = max(self.seen + 1, self._floor)
        if p.serving.model.hash == cur.hash:
            turn = self._turn(p.serving.model, seq, "query", cur.hash, req.token)
            self._noop[req.token] = reply = self._reply(turn, cur.hash)
            return [reply]
        t = self._take(p.serving, seq, "query", req.token)
        return [self._reply(t, t.replaced)]
