"""Model distribution between replicas: several `salat serve` processes serving the same skills.

A replica that makes a version current (trained it, or rolled back to it) announces it;
the other replicas fetch the file, check its SHA-256 and make it current under the same
number. Keys (under the namespace, default `salat`):

- `salat/models/<skill>` (publication): the announcement
  `{"skill", "version", "sha256", "size", "kind", "epoch", "origin", "server"}` (`origin`:
  the replica that made it current at that epoch; `server`: the one sending the message);
- `salat/models/<skill>/current` (queryable, every replica): that replica's announcement of
  its current version, for catch-up;
- `salat/models/<skill>/<version>` (queryable, every replica): the version's file,
  `{"skill", "version", "sha256", "meta", "data": <bytes>}` (`meta`: its version JSON);
  `not_trained` from a replica that does not hold it. Files are fetched on demand, never
  put in the announcement, so a large model costs one transfer per replica that needs it.

The rule that keeps replicas consistent:

- **Version numbers** are given by the replica that trains a version (its next number); a
  replica that imports it keeps that number and the trainer's metadata. The same number
  with the same SHA-256 is the same version everywhere.
- **Which version is current** is decided by the pair `(epoch, sha256)`: every activation
  made here (a training swap or a rollback) gets an epoch one above the highest this
  replica has seen; a replica makes an announced version current when its pair is greater
  than its own. Epochs order activations across replicas without clocks (a rollback wins
  over an older training, a newer training over the rollback); two replicas activating at
  the same epoch (trained at once) converge on the larger SHA-256, and the loser's file,
  if it holds the same number with other content, is moved aside
  (`SkillLibrary.import_version`). The pair is kept in `<data>/replication/<skill>.json`,
  so a restart keeps its place.
- **No loops**: a version made current by an import is not announced again (the library's
  `version` event of an import is recognised and skipped); an announcement that is not
  greater than the replica's own pair (its own, echoed back) is ignored.
- **Catch-up**: at start a replica asks every other (`QueryTarget.ALL`, no consolidation,
  which would keep one reply per key) for `salat/models/<skill>/current` of each of its
  skills and applies the greatest pair, before its training thread starts, so that a
  replica that starts later does not train what the others have. The query carries the
  asker's own announcement, and a replica whose pair is lower applies it: one catch-up
  that gets through reconciles both sides, also when the other side's own catch-up ran
  before it could see the asker (two replicas that trained a first version apart).

Skill definitions are not replicated: every replica must have the skill (shipped, or
defined on each). A skill this replica does not have is ignored in announcements.

This is how replicas with data folders share versions, e.g. replicas that cannot reach a
database. Replicas of one PostgreSQL store share them through the database instead
(`skills.following`), and `salat serve` turns this off for them (`ServeOptions.replicator`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import queue
import re
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zenoh

from ..core.files import write_atomic
from ..errors import SalatError
from ..skills.library import SkillLibrary
from .signing import MAX_EPOCH, Signer, Verifier
from .wire import ENCODING, ErrorCode, Keys, WireError, pack, unpack

__all__ = ["Announcement", "Replicator"]

log = logging.getLogger(__name__)

_ENCODING = zenoh.Encoding(ENCODING)
_STOP = object()
_STATE = "replication"
_MAX_MODEL_BYTES = 1 << 31
_MAX_VERSION = 2**31 - 1
# A version segment of a model key: ASCII digits only (`str.isdigit` also takes '²', '١').
_VERSION_SEGMENT = re.compile(r"[0-9]{1,10}")

# An announcement as a map: skill, version, sha256, size, kind, epoch, origin, server.
Announcement = dict[str, Any]


def _rank(a: Mapping[str, Any] | None) -> tuple[int, str]:
    return (-1, "") if a is None else (int(a["epoch"]), str(a["sha256"]))


def _bounded(value: Any, lo: int, hi: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


def _check_announcement(msg: Any, skill: str) -> Announcement:
    """A received announcement, validated; raises `WireError` (`bad_request`)."""
    if not isinstance(msg, Mapping) or msg.get("skill") != skill:
        raise WireError(ErrorCode.BAD_REQUEST, f"announcement of {skill!r} names another skill")
    version, epoch, sha = msg.get("version"), msg.get("epoch"), msg.get("sha256")
    if not (_bounded(version, 1, _MAX_VERSION) and _bounded(epoch, 0, MAX_EPOCH)):
        raise WireError(
            ErrorCode.BAD_REQUEST,
            f"announcement of {skill!r}: version must be an integer in [1, {_MAX_VERSION}] and "
            f"epoch in [0, {MAX_EPOCH}], got {version!r} and {epoch!r}",
        )
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise WireError(ErrorCode.BAD_REQUEST, f"announcement of {skill!r}: bad sha256")
    return dict(msg)


class Replicator:
    """Publishes this replica's new current versions and imports the other replicas'.

    Build it before the server (its `handlers` go to `SkillServer(handlers=...)`), then
    `start(server.session)` once the session is open (this catches up, blocking up to
    `timeout`), and `close()` before the session closes.

    Args:
        library: This replica's skills and versions.
        keys: Key expressions of the deployment.
        server_id: This replica's server id (named in its announcements).
        timeout: Seconds to wait for catch-up answers and for a file transfer.
        signer: Signs this replica's announcements (a replica that trains needs one where
            the others verify).
        verifier: The deployment's trusted trainer keys: an announcement none of them
            signed is refused, whatever its epoch. `None` accepts unsigned announcements
            (unauthenticated: any process on the network can make any version current).
    """

    def __init__(
        self,
        library: SkillLibrary,
        keys: Keys,
        server_id: str,
        *,
        timeout: float = 5.0,
        signer: Signer | None = None,
        verifier: Verifier | None = None,
    ) -> None:
        self.library = library
        self.keys = keys
        self.server_id = server_id
        self.timeout = float(timeout)
        self.signer = signer
        self.verifier = verifier
        self._state_dir = Path(library.data_dir) / _STATE
        self._mine: dict[str, Announcement | None] = {}
        self._importing: dict[str, tuple[int, str]] = {}  # skill → (version, sha256)
        self._lock = threading.Lock()  # never held while waiting for the library's lock
        self._apply_lock = threading.Lock()  # one import at a time
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._subscriber: Any = None
        for name in library.names:
            self._mine[name] = self._initial(name)

    # ------------------------------------------------------------------ state
    def _initial(self, name: str) -> Announcement | None:
        """This replica's announcement of a skill at start: the stored one, else epoch 0.

        The stored one is kept as it is while it names the current version, so that an
        imported version is answered at catch-up with its trainer's signature.
        """
        try:
            mv = self.library.current(name)
        except SalatError:
            return None
        sha = str(mv.meta.get("sha256", ""))
        stored = self._stored(name)
        if stored is not None and (stored["version"], stored["sha256"]) == (mv.version, sha):
            return {**stored, "server": self.server_id}
        epoch = 0 if stored is None else stored["epoch"]
        return self._announcement(name, mv.version, sha, epoch)

    def _stored(self, name: str) -> Announcement | None:
        """The announcement kept in the data folder, if readable and within bounds."""
        path = self._state_dir / f"{name}.json"
        if not path.is_file():
            return None
        try:
            return _check_announcement(json.loads(path.read_text()), name)
        except (ValueError, WireError) as exc:
            log.warning("%s: replication state refused (%s); epoch 0", path, exc)
            return None

    def _announcement(self, name: str, version: int, sha256: str, epoch: int) -> Announcement:
        sizes = {r.version: r.size for r in self.library.records(name)}
        ann = {
            "skill": name,
            "version": version,
            "sha256": sha256,
            "size": sizes.get(version, 0),
            "kind": self.library.spec(name).model.kind,
            "epoch": epoch,
            "origin": self.server_id,
            "server": self.server_id,
        }
        return ann if self.signer is None else self.signer.sign(ann)

    def _keep(self, ann: Announcement) -> None:
        self._mine[ann["skill"]] = ann
        self._state_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(self._state_dir / f"{ann['skill']}.json", json.dumps(ann))

    def current(self, name: str) -> Announcement | None:
        """This replica's announcement of a skill's current version (`None`: no version)."""
        with self._lock:
            ann = self._mine.get(name)
            return None if ann is None else {**ann, "server": self.server_id}

    # ------------------------------------------------------------------ lifecycle
    def handlers(self) -> dict[str, Any]:
        """Key expression → handler, for `SkillServer(handlers=...)`."""
        return {self.keys.model("*", "*"): self.answer}

    def start(self, session: zenoh.Session) -> None:
        """Subscribe to announcements, publish local activations, and catch up now."""
        self._session = session
        self._thread = threading.Thread(target=self._work, name="salat-replication", daemon=True)
        self._thread.start()
        self.library.subscribe(self._on_event)
        self._subscriber = session.declare_subscriber(self.keys.models("*"), self._on_sample)
        self.catch_up()

    def close(self) -> None:
        """Stop publishing and importing (before the session closes)."""
        self.library.unsubscribe(self._on_event)
        with self._lock:
            self._session = None
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception:  # already gone with a closed session
                log.debug("undeclare failed", exc_info=True)
            self._subscriber = None
        if self._thread is not None:
            self._jobs.put(_STOP)
            self._thread.join(timeout=self.timeout)
            self._thread = None

    # ------------------------------------------------------------------ queryable
    def answer(self, key: str, message: dict[str, Any] | None) -> dict[str, Any]:
        """`<ns>/models/<skill>/current` and `<ns>/models/<skill>/<version>` (see module doc).

        A catch-up's `message` is the asker's own announcement (or none): one greater
        than this replica's is applied here too, on the replication thread.

        Raises:
            WireError: `bad_request` for another key, `not_trained` for a version not held.
        """
        prefix = f"{self.keys.namespace}/models/"
        rest = key[len(prefix) :].split("/") if key.startswith(prefix) else []
        if len(rest) != 2 or not (rest[1] == "current" or _VERSION_SEGMENT.fullmatch(rest[1])):
            raise WireError(ErrorCode.BAD_REQUEST, f"key {key!r} is not {prefix}<skill>/<version>")
        skill, which = rest
        self.library.spec(skill)  # unknown_skill
        if which == "current":
            self._consider(skill, message)
            ann = self.current(skill)
            if ann is None:
                raise WireError(
                    ErrorCode.NOT_TRAINED, f"server {self.server_id}: {skill!r} has no version"
                )
            return ann
        version = int(which)
        if version not in self.library.versions(skill):
            raise WireError(
                ErrorCode.NOT_TRAINED,
                f"server {self.server_id} has no version {version} of {skill!r}",
            )
        meta = self.library.version_meta(skill, version)
        data = self.library.model_bytes(skill, version)
        return {
            "skill": skill,
            "version": version,
            "sha256": meta.get("sha256", ""),
            "meta": meta,
            "data": data,
        }

    def _consider(self, skill: str, message: dict[str, Any] | None) -> None:
        """Queue an asker's announcement that is ahead of this replica's for applying."""
        if message is None:
            return
        try:
            ann = _check_announcement(message, skill)
        except WireError as exc:
            log.warning("catch-up of %s from another replica: %s", skill, exc)
            return
        if _rank(ann) > _rank(self.current(skill)):
            self._jobs.put((self.keys.models(skill), pack(ann)))

    # ------------------------------------------------------------------ publishing
    def _on_event(self, skill: str, event: dict[str, Any]) -> None:
        """Library listener: announce a version made current here (not by an import)."""
        if event.get("event") != "version":
            return
        with self._lock:
            pair = (int(event["version"]), str(event["sha256"]))
            if self._importing.get(skill) == pair:
                return
            epoch = _rank(self._mine.get(skill))[0] + 1
            ann = self._announcement(skill, *pair, epoch)
            self._keep(ann)
            session = self._session
            if session is not None:
                session.put(self.keys.models(skill), pack(ann), encoding=_ENCODING)
        log.info("skill %s: announced version %d (epoch %d)", skill, pair[0], epoch)

    # ------------------------------------------------------------------ importing
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh's thread: hand over, never fetch here.
        try:
            self._jobs.put((str(sample.key_expr), sample.payload.to_bytes()))
        except Exception:
            log.exception("announcement callback failed")

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is _STOP:
                return
            key, payload = job
            try:
                skill = key.rsplit("/", 1)[-1]
                if skill not in self.library.names:
                    continue
                self.apply(_check_announcement(unpack(payload), skill))
            except SalatError as exc:
                log.warning("announcement on %s refused: %s", key, exc)
            except Exception:
                log.exception("announcement on %s not applied", key)

    def catch_up(self) -> list[Announcement]:
        """Ask every replica for its current versions; apply the greatest per skill.

        A skill whose file cannot be had (no replica sends it, a bad hash) keeps what it
        has here; the failure is logged, the other skills still catch up.

        Returns:
            The announcements applied (skills where another replica was ahead).
        """
        applied = []
        for skill in self.library.names:
            best = None
            for msg in self._ask_all(self.keys.model(skill, "current"), self.current(skill)):
                try:
                    ann = _check_announcement(msg, skill)
                except WireError as exc:
                    log.warning("catch-up of %s: %s", skill, exc)
                    continue
                if _rank(ann) > _rank(best):
                    best = ann
            try:
                if best is not None and self.apply(best):
                    applied.append(best)
            except SalatError as exc:
                log.warning("catch-up of %s: %s", skill, exc)
        return applied

    def apply(self, ann: Announcement) -> bool:
        """Make an announced version current here if its `(epoch, sha256)` is greater.

        Returns:
            Whether it was applied.

        Raises:
            SignatureError: No trusted key signed it (with a `verifier`).
            WireError: No replica sent a file with the announced hash.
            ModelFormatError: The file is not a model file.
            ConfigError: The model does not fit this replica's skill.
        """
        skill = ann["skill"]
        if self.verifier is not None:
            self.verifier.verify(ann)  # before anything is fetched or compared
        with self._apply_lock:
            if _rank(ann) <= _rank(self.current(skill)):
                return False
            version, sha = int(ann["version"]), str(ann["sha256"])
            held = version in self.library.versions(skill)
            if held and self.library.version_meta(skill, version).get("sha256") == sha:
                data, meta = b"", {}
            else:
                data, meta = self._fetch(skill, version, sha)
                meta["imported_from"] = str(ann.get("server", ""))
            with self._lock:
                self._importing[skill] = (version, sha)
            try:
                # The library's `version` event of this swap comes back to `_on_event` on
                # this thread, which recognises it by `_importing` and does not announce it.
                if data:
                    self.library.import_version(skill, version, data, sha, meta)
                else:
                    self.library.activate(skill, version)
            finally:
                with self._lock:
                    self._importing.pop(skill, None)
            with self._lock:
                self._keep(ann)
        log.info(
            "skill %s: version %d from server %s (epoch %d, sha256 %s...) is current",
            skill,
            version,
            ann.get("server"),
            ann["epoch"],
            sha[:12],
        )
        return True

    def _fetch(self, skill: str, version: int, sha: str) -> tuple[bytes, dict[str, Any]]:
        """The file of a version with this hash, from whichever replica holds it."""
        for msg in self._ask_all(self.keys.model(skill, version)):
            data = msg.get("data")
            # Checked here too, so that one damaged copy does not stop a good one.
            if isinstance(data, bytes) and hashlib.sha256(data).hexdigest() == sha:
                meta = msg.get("meta")
                return data, dict(meta) if isinstance(meta, Mapping) else {}
        raise WireError(
            ErrorCode.NO_SERVER, f"no replica sent version {version} of {skill!r} ({sha[:12]}...)"
        )

    def _ask_all(self, key: str, message: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
        """Every replica's ok answer on a key (errors and undecodable answers skipped)."""
        session = self._session
        if session is None:
            return []
        replies = session.get(
            key,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self.timeout,
            **({} if message is None else {"payload": pack(message), "encoding": _ENCODING}),
        )
        out = []
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                out.append(unpack(reply.ok.payload.to_bytes(), max_bytes=_MAX_MODEL_BYTES))
            except WireError as exc:
                log.warning("answer on %s: %s", key, exc)
        return out
