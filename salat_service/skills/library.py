"""The skill library: skill specs and their versioned trained models, training, swap.

The versions live in a version store (`store.VersionStore`): the data folder by default
(`store.folder`, its layout), or the PostgreSQL database that the replicas of a fleet share
(`store.pg_versions`), where another replica's new current version reaches this library
through `follow` (`following.VersionFollower`). In memory each skill's current
`ModelVersion` is one reference that `activate` replaces: a query takes that reference
once (`current`) and finishes on it even if a new version is swapped in meanwhile.

`SkillLibrary.train` wraps `training.train_skill` (or `train_spawned`) with status
reporting and stores the result.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..core.demos import Demonstration
from ..errors import ConfigError, ModelFormatError, SalatError, StoreUnavailableError, choices
from ..models import Progress, SkillModel, load_model_bytes, model_bytes
from ..store.folder import FileVersionStore
from ..store.versions import StoreEvent, VersionRecord, VersionStore
from .sources import training_demos
from .spec import SkillSpec
from .training import (
    RunProgress,
    TrainingCancelled,
    TrainingStatus,
    check_fits,
    new_run_id,
    train_skill,
    train_spawned,
)
from .verified import warm_draws
from .versions import MODELS_DIR, ModelVersion, default_data_dir, model_file

__all__ = ["NotTrainedError", "SkillLibrary", "UnknownSkillError", "defined_specs"]

log = logging.getLogger(__name__)


class UnknownSkillError(SalatError, KeyError):
    """No skill of that name; the message lists the skills there are."""

    def __str__(self) -> str:
        return str(self.args[0])


class NotTrainedError(SalatError, RuntimeError):
    """A skill has no model version yet.

    Attributes:
        status: The skill's `TrainingStatus` (stage and progress when training).
    """

    def __init__(self, message: str, status: TrainingStatus) -> None:
        super().__init__(message)
        self.status = status


def defined_specs(
    data_dir: str | os.PathLike[str] | None = None, *, versions: VersionStore | None = None
) -> dict[str, SkillSpec]:
    """The skills defined at run time (`SkillLibrary.define`), as a version store keeps them.

    Args:
        data_dir: The data folder whose definitions to read; default `default_data_dir()`.
        versions: The version store to read instead (e.g. a shared database's).

    Raises:
        ConfigError: A stored definition that is not valid JSON or not a valid spec.
        StoreUnavailableError: A database store does not answer.
    """
    if versions is None:
        versions = FileVersionStore(data_dir if data_dir is not None else default_data_dir())
    return {
        name: _defined_spec(versions, name, definition)
        for name, definition in versions.definitions().items()
    }


def _defined_spec(versions: VersionStore, name: str, definition: Mapping[str, Any]) -> SkillSpec:
    source = versions.definition_source(name)
    spec = SkillSpec.from_dict(dict(definition), source=source)
    if spec.name != name:
        raise ConfigError(f"{source}: name {spec.name!r} differs from the name it is kept under")
    return spec


# ---------------------------------------------------------------------------- library
class SkillLibrary:
    """Skill specs and their trained model versions.

    Thread-safe: queries call `current` from worker threads while a training thread
    calls `add_version`.

    Args:
        specs: Skill name → spec (shipped skills, plus any defined at run time).
        data_dir: The data folder; default `default_data_dir()`.
        load: Load every skill's current version from the version store now.
        versions: Where definitions and versions are kept; default the data folder
            (`FileVersionStore(data_dir)`). The library does not close it.
    """

    def __init__(
        self,
        specs: Mapping[str, SkillSpec],
        data_dir: str | os.PathLike[str] | None = None,
        *,
        load: bool = True,
        versions: VersionStore | None = None,
    ) -> None:
        self.data_dir = Path(data_dir) if data_dir is not None else default_data_dir()
        self.version_store = versions if versions is not None else FileVersionStore(self.data_dir)
        self._specs: dict[str, SkillSpec] = dict(specs)
        self._current: dict[str, ModelVersion] = {}
        # Each skill's versions as last read: `info` keeps answering while a database is down.
        self._records: dict[str, list[VersionRecord]] = {}
        self._status: dict[str, TrainingStatus] = {n: TrainingStatus() for n in self._specs}
        self._lock = threading.RLock()
        self._closing = threading.Event()
        self._listeners: list[Callable[[str, dict[str, Any]], None]] = []
        if load:
            for name in self._specs:
                self._load_current(name)

    # ------------------------------------------------------------------ specs
    @property
    def names(self) -> tuple[str, ...]:
        """Skill names, sorted."""
        return tuple(sorted(self._specs))

    def spec(self, name: str) -> SkillSpec:
        """A skill's spec.

        Raises:
            UnknownSkillError: No such skill; the message lists the skills.
        """
        try:
            return self._specs[name]
        except KeyError:
            raise UnknownSkillError(
                f"unknown skill {name!r}; skills: {choices(self._specs) or '(none)'}"
            ) from None

    def add_skill(self, spec: SkillSpec) -> None:
        """Add a skill (defined at run time); it starts with no version.

        Raises:
            ConfigError: A skill of that name exists.
        """
        with self._lock:
            if spec.name in self._specs:
                where = self._specs[spec.name].source
                raise ConfigError(f"skill {spec.name!r} exists already ({where})")
            self._specs[spec.name] = spec
            self._status[spec.name] = TrainingStatus()
            self._load_current(spec.name)

    def define(self, spec: SkillSpec) -> None:
        """Add a skill defined at run time and keep its definition in the version store.

        The definition survives a restart (`defined_specs` reads it back): in the data
        folder as `<data>/skills/<name>.json`, or in the shared database, where the other
        replicas add it too (`follow`). The skill starts with no version.

        Raises:
            ConfigError: A skill of that name exists (shipped or defined, here or, in a
                shared store, by another replica).
        """
        with self._lock:
            if spec.name in self._specs:
                where = self._specs[spec.name].source
                raise ConfigError(f"skill {spec.name!r} exists already ({where})")
            self.version_store.define(spec.name, spec.to_dict())
            self.add_skill(spec)

    # ------------------------------------------------------------------ versions
    def skill_dir(self, name: str) -> Path:
        """Where a skill's model versions live in the data folder (a folder version store)."""
        self.spec(name)
        return self.data_dir / MODELS_DIR / name

    def model_path(self, name: str, version: int) -> Path:
        """The model file of a version in the data folder (a folder version store)."""
        return model_file(self.skill_dir(name), version)

    def records(self, name: str) -> list[VersionRecord]:
        """A skill's stored versions, oldest first, without their bytes.

        While a database store does not answer, the versions as last read (logged).
        """
        self.spec(name)
        try:
            records = self.version_store.versions(name)
        except StoreUnavailableError as exc:
            if name not in self._records:
                raise
            log.warning("skill %s: versions as last read (%s)", name, exc)
            return self._records[name]
        self._records[name] = records
        return records

    def versions(self, name: str) -> list[int]:
        """A skill's stored version numbers, ascending."""
        return [r.version for r in self.records(name)]

    def current(self, name: str) -> ModelVersion:
        """The version that answers queries now; hold on to it for a whole query.

        Raises:
            UnknownSkillError: No such skill.
            NotTrainedError: No version yet; carries the training status.
        """
        self.spec(name)
        mv = self._current.get(name)
        if mv is not None:  # the query path takes no lock
            return mv
        with self._lock:  # both again, together: a swap between the reads would look "idle"
            mv = self._current.get(name)
            status = self.status(name)
        if mv is None:
            what = {
                "training": f"is training ({status.progress:.0%} done, {status.stage or 'start'})",
                "queued": "is queued for training",
                "failed": f"has no usable model ({status.error})",
            }.get(status.state, "has no trained model")
            raise NotTrainedError(f"skill {name!r} {what}", status)
        return mv

    def status(self, name: str) -> TrainingStatus:
        """A copy of the skill's training status."""
        self.spec(name)
        with self._lock:
            s = self._status[name]
            return TrainingStatus(**vars(s))

    def add_version(
        self,
        name: str,
        model: SkillModel,
        meta: Mapping[str, Any] | None = None,
        *,
        activate: bool = True,
    ) -> ModelVersion:
        """Store a fitted model as the skill's next version and (by default) make it current.

        Args:
            name: The skill.
            model: The fitted model.
            meta: Extra metadata of the version (`store.versions.version_meta` sets its
                identity: skill, version, sha256).
            activate: Make it current; `False` keeps it aside (stored, listed in
                `history`, available to `activate`).

        Returns:
            The new version.
        """
        return self._add(name, model, meta, activate)

    def _add(
        self,
        name: str,
        model: SkillModel,
        meta: Mapping[str, Any] | None,
        activate: bool,
        outcome: Mapping[str, Any] | None = None,
    ) -> ModelVersion:
        """`add_version`; `outcome`: the training run's fields of the `version` event."""
        spec = self.spec(name)
        check_fits(spec, model, "got")
        data = model_bytes(model)
        with self._lock:
            # Stored and made current in one step of the store (one transaction in a
            # database), then served here.
            record = self.version_store.add_version(
                name, data, {"kind": model.kind, **(meta or {})}, activate=activate
            )
            mv = ModelVersion(name, record.version, model, dict(record.meta))
            if activate:
                self._serve(mv, outcome)
            return mv

    def import_version(
        self,
        name: str,
        version: int,
        data: bytes,
        sha256: str,
        meta: Mapping[str, Any] | None = None,
    ) -> ModelVersion:
        """Store a model file made elsewhere (another replica's) under its number; make it current.

        For replicas that share versions over Zenoh (`network.replication`), each with its
        own data folder; replicas of one database have nothing to import. The version
        keeps the number and metadata it was given. A stored version of that number with
        the same content is only made current; one with other content (trained here at the
        same time) is moved aside as `v<n>.<sha256[:12]>.replaced.safetensors` (and
        `.json`), kept but no longer listed (`FileVersionStore.import_version`).

        Args:
            name: The skill.
            version: Its version number (>= 1).
            data: The model file's bytes (the SkillModel file format).
            sha256: The file's SHA-256 as announced (hex); checked against `data`.
            meta: Its metadata (the other replica's version JSON).

        Returns:
            The version, now current.

        Raises:
            ModelFormatError: `data` does not hash to `sha256` or is not a model file.
            ConfigError: The model does not fit the skill (frames, dimension), or the
                versions are in a database (nothing to import).
        """
        spec = self.spec(name)
        store = self.version_store
        if not isinstance(store, FileVersionStore):
            raise ConfigError(
                f"skill {name!r}: the versions are shared in {store.location}; there is "
                "nothing to import"
            )
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha256:
            raise ModelFormatError(
                f"skill {name!r} version {version}: received {len(data)} bytes hash to "
                f"{digest[:12]}..., the announcement says {sha256[:12]}..."
            )
        model = load_model_bytes(data, f"skill {name!r}: imported version {version}")
        check_fits(spec, model, f"imported version {version} has")
        with self._lock:
            record = store.import_version(name, version, data, meta)
            mv = ModelVersion(name, version, model, dict(record.meta))
            self._serve(mv)
            return mv

    def version_meta(self, name: str, version: int) -> dict[str, Any]:
        """The metadata stored with a version.

        Raises:
            ConfigError: No such version.
        """
        self.spec(name)
        return dict(self.version_store.version(name, version).meta)

    def model_bytes(self, name: str, version: int) -> bytes:
        """A stored version's model file, checked against its SHA-256.

        Raises:
            ConfigError: No such version.
            ModelFormatError: The stored bytes are damaged.
        """
        self.spec(name)
        return self.version_store.model_bytes(name, version)

    def history(self, name: str) -> list[dict[str, Any]]:
        """Every stored version, oldest first.

        Each entry holds the version's scalar metadata, `current`, its `evaluation` when it
        was judged, and `rejected` (why) for a version kept aside.
        """
        mv = self._current.get(name)
        out = []
        for record in self.records(name):
            meta = record.meta
            entry = {k: v for k, v in meta.items() if isinstance(v, str | int | float | bool)}
            entry["version"] = record.version
            entry["current"] = mv is not None and mv.version == record.version
            if isinstance(meta.get("evaluation"), Mapping):
                entry["evaluation"] = dict(meta["evaluation"])
            out.append(entry)
        return out

    def activate(self, name: str, version: int) -> ModelVersion:
        """Make a stored version current (a rollback when it is older).

        In a shared store the change is one committed row, which the other replicas follow.

        Raises:
            ConfigError: No such version (the message lists the stored ones), or its
                model does not fit the skill.
            ModelFormatError: Its stored model is damaged.
        """
        self.spec(name)
        with self._lock:
            mv = self._load(self.version_store.version(name, version))
            self.version_store.activate(name, version)
            self._serve(mv)
            return mv

    def follow(self, event: StoreEvent) -> None:
        """Apply a change that another replica made to the shared version store.

        A `skill` event adds the skill defined there (a skill of the same name here, e.g.
        a shipped one, stays as it is); a `version` event serves the version that became
        current unless it is served already (the replica's own change, or one seen twice).
        Called by `following.VersionFollower`.

        Raises:
            ConfigError: The definition is not a valid spec, or the version's model does
                not fit the skill (the current version stays).
            ModelFormatError: The version's stored model is damaged.
            StoreUnavailableError: The database does not answer.
        """
        if event.event == "skill":
            if event.skill not in self._specs:
                definition = self.version_store.definitions().get(event.skill)
                if definition is not None:
                    self.add_skill(_defined_spec(self.version_store, event.skill, definition))
                    log.info("skill %s: defined by another replica", event.skill)
            return
        if event.skill not in self._specs or event.version is None:
            return
        with self._lock:
            mv = self._current.get(event.skill)
            if mv is not None and (mv.version, mv.meta.get("sha256")) == (
                event.version,
                event.sha256,
            ):
                return
            self._serve(self._load(self.version_store.version(event.skill, event.version)))
        log.info(
            "skill %s: version %d, made current by another replica", event.skill, event.version
        )

    def _load(self, record: VersionRecord) -> ModelVersion:
        """A stored version's model, loaded and checked against its skill's spec.

        Raises:
            ConfigError: The model does not fit the skill.
            ModelFormatError: The stored bytes are damaged or not a model file.
        """
        where = self.version_store.where(record.skill, record.version)
        model = load_model_bytes(
            self.version_store.model_bytes(record.skill, record.version), where
        )
        spec = self._specs[record.skill]
        if model.dim_ != spec.dim or model.n_frames_ != len(spec.frames):
            raise ConfigError(
                f"{where}: a model of {model.n_frames_} frames in {model.dim_}D does not fit "
                f"skill {record.skill!r} ({len(spec.frames)} frames in {spec.dim}D); move it "
                "away or fix the spec"
            )
        return ModelVersion(record.skill, record.version, model, dict(record.meta))

    def _serve(self, mv: ModelVersion, outcome: Mapping[str, Any] | None = None) -> None:
        """Serve `mv` from now on and say so; `outcome`: the training run's fields of the event.

        The store says it is current already (what a restart, or another replica, serves).
        """
        self._ready(mv)
        self._current[mv.skill] = mv
        self._emit(
            mv.skill,
            {
                "event": "version",
                "version": mv.version,
                "kind": mv.model.kind,
                "sha256": str(mv.meta.get("sha256", "")),
                **(outcome or {}),
            },
        )

    def _ready(self, mv: ModelVersion) -> None:
        """Prepare a version to answer its first queries as quickly as the later ones.

        A skill with a check answers in mode `verified` by default: its model draws the
        default search's sample batches now (`warm_draws`), not on its first requests.
        """
        if self._specs[mv.skill].check is not None:
            warm_draws(mv.model)

    # ------------------------------------------------------------------ events
    def subscribe(self, listener: Callable[[str, dict[str, Any]], None]) -> None:
        """Call `listener(skill, event)` on every event.

        Events are maps: `{"event": "version", "version", "kind", "sha256"}` when a
        version becomes current (with `run`, `outcome` `"activated"` and `reason` when a
        training run made it), `{"event": "training", **TrainingStatus.to_dict()}` when
        training is queued, starts, progresses, ends or fails, and `{"event": "rejected",
        "version", "reason", "run", "outcome": "kept aside"}` when a candidate is kept
        aside (see `train`'s `judge`).
        Listeners run on the thread that caused the event and must return quickly; their
        exceptions are logged, not raised.
        """
        self._listeners.append(listener)

    def unsubscribe(self, listener: Callable[[str, dict[str, Any]], None]) -> None:
        """Stop calling a listener given to `subscribe`."""
        if listener in self._listeners:
            self._listeners.remove(listener)

    def _emit(self, skill: str, event: dict[str, Any]) -> None:
        for listener in list(self._listeners):
            try:
                listener(skill, event)
            except Exception:
                log.exception("event listener failed on %s", skill)

    def _set_status(self, name: str, status: TrainingStatus) -> None:
        with self._lock:
            self._status[name] = status
        self._emit(name, {"event": "training", **status.to_dict()})

    def _load_current(self, name: str) -> None:
        """Load the stored current version; one that cannot serve marks the skill failed.

        A stale or damaged model file must not keep the other skills from being served:
        the skill reports why (`status(name).error`) and counts as untrained, so that
        `salat serve` trains a new version.
        """
        try:
            self.records(name)  # what `info` answers while a database is down
            version = self.version_store.current(name)
            if version is not None:
                mv = self._load(self.version_store.version(name, version))
                self._ready(mv)
                self._current[name] = mv
        except (ConfigError, ModelFormatError, OSError, StoreUnavailableError) as exc:
            log.warning("skill %s: stored model not loaded: %s", name, exc)
            self._status[name] = TrainingStatus(state="failed", error=f"cannot load: {exc}")

    # ------------------------------------------------------------------ training
    def untrained(self) -> list[str]:
        """Skills with no current version."""
        return [n for n in self.names if n not in self._current]

    def mark_queued(self, names: Sequence[str], run: str = "", *, stage: str = "") -> None:
        """Report skills as waiting for training (before a training thread reaches them).

        Args:
            names: The skills.
            run: Id of the queued run, for its status events.
            stage: What it waits for, if more than its turn (another replica's training).
        """
        for n in names:
            self.spec(n)
            self._set_status(n, TrainingStatus(state="queued", stage=stage, run=run))

    def report(self, name: str, status: TrainingStatus) -> None:
        """Set a skill's training status and emit it (a run that its trainer did not train).

        Raises:
            UnknownSkillError: No such skill.
        """
        self.spec(name)
        self._set_status(name, status)

    def train(
        self,
        name: str,
        demos: Sequence[Demonstration] | None = None,
        *,
        progress: Callable[[str, Progress], None] | None = None,
        spawn: bool = False,
        judge: Callable[[SkillModel], tuple[bool, dict[str, Any]]] | None = None,
        meta: Mapping[str, Any] | None = None,
        run: str | None = None,
        priority: str | None = None,
    ) -> ModelVersion:
        """Train a new version of a skill (blocking) and make it current.

        Every event of the run carries its id (`run`): the `training` status events, and
        the outcome, which is the `version` event of the new version with `outcome`
        `"activated"` or, for a candidate kept aside, the `rejected` event with `outcome`
        `"kept aside"`; both say why (`reason`).

        Args:
            name: The skill.
            demos: Demonstrations; default `training_demos(spec)`.
            progress: Called with `(skill, Progress)` events besides the status update.
            spawn: Train in a spawned child process at lower priority (`train_spawned`),
                so that a serving process keeps its cores and its GIL for queries.
            judge: Called with the fitted candidate before it is stored; returns whether
                to swap it in and an evaluation map (kept in the version's metadata as
                `evaluation`, with its `reason`). A candidate it refuses is stored as a
                version kept aside, with `rejected` (the reason) in its metadata and a
                `{"event": "rejected", "version", "reason"}` event.
            meta: Extra metadata of the new version (e.g. `source`).
            run: Id of the run (kept in the version's metadata too); default a new one
                (`new_run_id`).
            priority: With `spawn`, the child's CPU priority instead of the skill's
                `[training] priority`.

        Returns:
            The new version (not current when `judge` refused it).

        Raises:
            TrainingCancelled: `close()` was called meanwhile.
        """
        spec = self.spec(name)
        run = run or new_run_id()
        started = time.time()
        statuses = RunProgress(started, run)
        self._set_status(name, TrainingStatus(state="training", started=started, run=run))

        def report(event: Progress) -> None:
            if self._closing.is_set():
                raise TrainingCancelled(f"training of {name!r} cancelled")
            self._set_status(name, statuses.at(event))
            if progress is not None:
                progress(name, event)

        try:
            source = "given"
            if demos is None:
                demos, source = training_demos(spec)
            if spawn:
                model = train_spawned(
                    spec, demos, progress=report, cancel=self._closing, priority=priority
                )
            else:
                model = train_skill(spec, demos, progress=report)
            self._set_status(name, statuses.done())
            info: dict[str, Any] = {
                "n_demos": len(demos),
                "source": source,
                "train_seconds": time.time() - started,
                "run": run,
                **(meta or {}),
            }
            swap, reason = True, "swapped in without a comparison (no judge)"
            if judge is not None:
                swap, evaluation = judge(model)
                info["evaluation"] = evaluation
                reason = str(evaluation.get("reason") or ("no worse" if swap else "judged worse"))
                if not swap:
                    info["rejected"] = reason
            outcome = {
                "run": run,
                "outcome": "activated" if swap else "kept aside",
                "reason": reason,
            }
            with self._lock:  # nothing swaps between storing and the outcome
                mv = self._add(name, model, info, swap, outcome)
                if not swap:
                    self._emit(name, {"event": "rejected", "version": mv.version, **outcome})
        except TrainingCancelled:
            self._set_status(
                name, TrainingStatus(state="idle", error="cancelled: the library closed", run=run)
            )
            raise
        except Exception as exc:
            error = f"{type(exc).__name__}: {exc}"
            self._set_status(
                name, TrainingStatus(state="failed", started=started, error=error, run=run)
            )
            raise
        self._set_status(name, TrainingStatus())
        return mv

    def close(self) -> None:
        """Stop training: in-process runs at their next progress event, spawned ones now."""
        self._closing.set()
