"""Retraining while serving: the retrain policy and the training threads.

A skill learns from its source demonstrations (`[training] source`, e.g. the paper's
human data; none for `teleop` skills) plus the accepted demonstrations of the demo store
outside the held-out ones (`heldout.split_held_out`).

Policy (checked after every accepted demonstration, `Retrainer.on_outcome`):

- a skill with no version and no source (`teleop`) is first trained once the store holds
  `min_demos` trainable demonstrations of it;
- a skill with a version is retrained after `retrain_every` new accepted demonstrations
  (counted from the newest stored version's `last_demo_id`, so a restart does not lose
  count and a candidate kept aside does not trigger again at once);
- `Retrainer.request` (the `train` queryable) retrains now.

Compare before swap (`heldout.judge`): the candidate is swapped in only if it is no worse
than the current version on the held-out demonstrations. Otherwise it is kept aside as a
stored version that is not current (`SkillLibrary.history` shows why; `rollback` can still
make it current), and a `rejected` event says why.

Training runs in a spawned child process at the skill's `[training] priority` (default
`low`: nice +5; `Retrainer(priority=...)` sets one for every skill; `train_spawned`),
driven by background threads, `jobs` runs at a time (default 2, so that a first start
trains two shipped skills at once) and one run of a skill at a time; queries keep being
answered by the current version.

Replicas of one shared store (`VersionStore.shared`): a run trains only while it holds the
skill's training lease (`VersionStore.try_lock_training`, a PostgreSQL advisory lock that
ends with its holder), so exactly one replica trains a skill at a time; a run whose lease
is held elsewhere waits for it (status `queued`, its stage naming the holder). Once it has
the lease, a run is skipped when another replica stored a version since the run was
requested that trained on every demonstration there was then (`covering`): two replicas
asked at once train once. A holder that dies frees the lease, and the waiting run trains.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from ..core.demos import Demonstration
from ..errors import ConfigError, InputError
from ..models import SkillModel
from ..store import Store
from ..store.versions import Lease, VersionRecord
from .checkers import resolve_checker
from .heldout import judge, split_held_out
from .library import NotTrainedError, SkillLibrary
from .sources import training_demos
from .spec import SkillSpec, check_priority
from .training import TrainingCancelled, TrainingStatus, new_run_id
from .versions import ModelVersion

__all__ = ["DEFAULT_JOBS", "TRAINING_THREAD", "Retrainer", "check_jobs"]

log = logging.getLogger(__name__)

TRAINING_THREAD = "salat-training"  # the first training thread's name; the others add -1, -2…

# Training runs at once (`Retrainer`, `salat serve --train-jobs`).
DEFAULT_JOBS = 2

# How often a run waiting for another replica's training lease asks again [s].
LEASE_RETRY = 1.0


@dataclass(frozen=True)
class _Request:
    """A queued run, and what the store held when it was asked for.

    Attributes:
        run: The run's id.
        newest: The skill's newest stored version number then (0: none).
        last_demo: The newest stored demonstration's id then (0: none).
    """

    run: str
    newest: int = 0
    last_demo: int = 0


def check_jobs(jobs: object) -> int:
    """`jobs` if it is a valid number of training runs at once.

    Raises:
        ConfigError: It is not a positive integer.
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"training jobs must be a positive integer, got {jobs!r}")
    return jobs


class Retrainer:
    """The training threads of a serving process, with the retrain policy.

    Args:
        library: The skills and their versions.
        store: The demo store (accepted live demonstrations).
        spawn: Train in a spawned lower-priority process (`train_spawned`); `False` trains
            in this process (for tests of the policy only).
        progress: Show a progress bar per training run.
        priority: CPU priority of every skill's training process (`salat serve
            --train-priority`); default each skill's `[training] priority`.
        holder: Names this server to the replicas of a shared store (its server id): in
            the training lease, and as the `trainer` of the versions it stores.
        jobs: Runs trained at once, each of another skill. Two by default: on a first
            start nothing serves the untrained skills yet, and the children's lower
            priority keeps the server's queries ahead of them on a busy core.

    Raises:
        ConfigError: `priority` is not one of `spec.TRAINING_PRIORITIES`, or `jobs` is
            not a positive integer.
    """

    def __init__(
        self,
        library: SkillLibrary,
        store: Store,
        *,
        spawn: bool = True,
        progress: bool = False,
        priority: str | None = None,
        holder: str = "",
        jobs: int = DEFAULT_JOBS,
    ) -> None:
        self.jobs = check_jobs(jobs)
        self.library = library
        self.store = store
        self.spawn = spawn
        self.progress = progress
        self.priority = None if priority is None else check_priority(priority, "train priority")
        self.holder = holder
        self._pending: dict[str, _Request] = {}  # skill -> its queued run, in the order queued
        self._active: set[str] = set()  # skills training now
        self._wake = threading.Condition()
        self._stopped = False
        self._source: dict[str, tuple[list[Demonstration], str]] = {}
        self._threads: list[threading.Thread] = []

    def start(self, train_untrained: bool = True) -> None:
        """Start the training threads; queue every skill the policy says is due.

        Args:
            train_untrained: Also queue skills with no version that have source
                demonstrations (the first training of shipped skills).
        """
        for name in self.library.names:
            reason = self.due(name, untrained=train_untrained)
            if reason:
                self.request(name, reason)
        for i in range(self.jobs):
            name = TRAINING_THREAD if i == 0 else f"{TRAINING_THREAD}-{i}"
            self._threads.append(threading.Thread(target=self._run, name=name, daemon=True))
            self._threads[-1].start()

    def close(self, timeout: float = 0.5) -> None:
        """Stop: the runs in progress are cancelled (`SkillLibrary.close` ends them)."""
        with self._wake:
            self._stopped = True
            self._wake.notify_all()
        deadline = time.monotonic() + timeout
        for thread in self._threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))

    # ------------------------------------------------------------------ policy
    def _last_demo_id(self, name: str) -> int | None:
        """The newest stored version's `last_demo_id` (0 if trained without the store).

        `None` when the skill has no version.
        """
        versions = self.library.versions(name)
        if not versions:
            return None
        return int(self.library.version_meta(name, versions[-1]).get("last_demo_id", 0))

    def due(self, name: str, *, untrained: bool = False) -> str:
        """Why the policy wants `name` trained now, or `""`.

        Args:
            name: The skill.
            untrained: Count "no version yet, but source demonstrations" as due.
        """
        tr = self.library.spec(name).training
        last = self._last_demo_id(name)
        summaries = self.store.list(name)
        if last is None:
            if tr.origin != "teleop":
                return "no model yet" if untrained else ""
            train, _ = split_held_out(summaries, tr.holdout_every)
            accepted = [s for s in summaries if s.success is not False]
            if len(accepted) >= tr.min_demos and train:
                return f"{len(accepted)} demonstrations (min_demos {tr.min_demos})"
            return ""
        new = [s for s in summaries if s.demo_id > last and s.success is not False]
        if tr.retrain_every is not None and len(new) >= tr.retrain_every:
            return f"{len(new)} new demonstrations (retrain_every {tr.retrain_every})"
        return ""

    def on_outcome(self, outcome: Any, demo_id: int | None) -> None:
        """`TeleopService.on_outcome` hook: queue the skill if an accepted demo makes it due."""
        if demo_id is None:
            return
        with self._wake:
            # A run queued or under way already: demonstrations arriving meanwhile count
            # toward the next one (from the new version's `last_demo_id`).
            if outcome.skill in self._active or outcome.skill in self._pending:
                return
        try:
            reason = self.due(outcome.skill)
        except Exception:  # a skill removed meanwhile, a store error: not the ingest's problem
            log.exception("retrain policy for %s", outcome.skill)
            return
        if reason:
            self.request(outcome.skill, reason)

    def request(self, name: str, reason: str = "requested") -> dict[str, Any]:
        """Queue a training run of `name` (once: a skill already waiting is not added again).

        A run waiting in the queue has not read its demonstrations yet, so a request for a
        skill already waiting is answered with that run; one while the skill trains queues
        the next run (the run under way trains on what it read when it started).

        Returns:
            `{"status": "queued", "position": n, "reason", "run"}` (`position` 0: next to
            run; `run` the id that the run's events carry), or `status` `already_queued`
            with the waiting run's id.

        Raises:
            UnknownSkillError: No such skill.
            InputError: The skill has nothing to train on.
        """
        spec = self.library.spec(name)
        if spec.training.origin == "teleop":
            train, _ = split_held_out(self.store.list(name), spec.training.holdout_every)
            if not train:
                raise InputError(
                    f"skill {name!r} has no demonstrations to train on yet (none held in "
                    "the demo store outside the held-out ones); record some first"
                )
        with self._wake:
            if name in self._pending:
                return {
                    "status": "already_queued",
                    "position": list(self._pending).index(name),
                    "reason": reason,
                    "run": self._pending[name].run,
                }
            run = new_run_id()
            self._pending[name] = self._asked(name, run)
            position = len(self._pending) - 1
            if name not in self._active:
                self.library.mark_queued([name], run)
            self._wake.notify_all()
        log.info("skill %s: training run %s queued (%s)", name, run, reason)
        return {"status": "queued", "position": position, "reason": reason, "run": run}

    def _asked(self, name: str, run: str) -> _Request:
        """A run requested now, with what a replica's version must cover to spare it."""
        if not self.library.version_store.shared:
            return _Request(run)
        versions = self.library.versions(name)
        last_demo = max((s.demo_id for s in self.store.list(name)), default=0)
        return _Request(run, versions[-1] if versions else 0, last_demo)

    # ------------------------------------------------------------------ training
    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._stopped and (taken := self._take()) is None:
                    self._wake.wait()
                if self._stopped:
                    return
            name, request = taken
            try:
                self._train_once(name, request)
            except TrainingCancelled:
                return
            except Exception as exc:
                log.exception("skill %s: training failed", name)
                self._failed(name, request.run, exc)
            finally:
                with self._wake:
                    self._active.discard(name)
                    self._wake.notify_all()  # the skill's next run may start now

    def _failed(self, name: str, run: str, exc: Exception) -> None:
        """Report a run that failed before its fit did (reading its source, the store).

        A failed fit has reported itself (`SkillLibrary.train`); without this, a skill
        whose source cannot be read would say `queued` for ever.
        """
        status = self.library.status(name)
        if status.run == run and status.state != "failed":
            error = f"{type(exc).__name__}: {exc}"
            self.library.report(name, TrainingStatus(state="failed", error=error, run=run))

    def _take(self) -> tuple[str, _Request] | None:
        """The oldest queued run of a skill not training now, made active (under `_wake`)."""
        name = next((n for n in self._pending if n not in self._active), None)
        if name is None:
            return None
        self._active.add(name)
        return name, self._pending.pop(name)

    def _train_once(self, name: str, request: _Request) -> None:
        """Train a queued run under the skill's lease, unless a replica's version covers it."""
        with self._lease(name, request.run):
            covering = self.covering(name, request)
            if covering is not None:
                trainer = covering.meta.get("trainer") or "another replica"
                why = (
                    f"not trained: version {covering.version}, trained by {trainer} since the "
                    "request, covers every demonstration there was"
                )
                log.info("skill %s: run %s %s", name, request.run, why)
                self.library.report(name, TrainingStatus(state="idle", error=why, run=request.run))
                return
            self.train(name, request.run)

    def _lease(self, name: str, run: str) -> Lease:
        """The skill's training lease, once no other replica holds it.

        Raises:
            TrainingCancelled: `close()` was called while waiting.
        """
        store = self.library.version_store
        while True:
            lease = store.try_lock_training(name, self.holder)
            if lease is not None:
                return lease
            holder = store.training_holder(name) or "another replica"
            self.library.mark_queued([name], run, stage=f"waiting: {holder} trains it")
            with self._wake:
                if self._stopped or self._wake.wait_for(lambda: self._stopped, LEASE_RETRY):
                    raise TrainingCancelled(f"training of {name!r} cancelled while waiting")

    def covering(self, name: str, request: _Request) -> VersionRecord | None:
        """A version another replica stored since `request` that trained on all it asked for.

        That is a version newer than the newest at the request, made by another trainer,
        whose `last_demo_id` reaches the newest demonstration at the request. Only on a
        shared store: one server's runs never cover each other (a request while a run
        trains asks for one more run).
        """
        if not self.library.version_store.shared:
            return None
        for record in reversed(self.library.records(name)):
            if record.version <= request.newest:
                return None
            if record.meta.get("trainer") != self.holder and (
                int(record.meta.get("last_demo_id", 0)) >= request.last_demo
            ):
                return record
        return None

    def _source_demos(self, spec: SkillSpec) -> tuple[list[Demonstration], str]:
        if spec.name not in self._source:  # the paper's data is read once per skill
            self._source[spec.name] = training_demos(spec)
        return self._source[spec.name]

    def train(self, name: str, run: str | None = None) -> ModelVersion:
        """Train `name` now; swap the candidate in if it is no worse on the held-out demos.

        It trains on the skill's source and the store's training demonstrations.

        Args:
            name: The skill.
            run: Id of the run (`request` gave it out); default a new one.

        Returns:
            The new version (not current when it was kept aside).
        """
        spec = self.library.spec(name)
        source, described = self._source_demos(spec)
        summaries = self.store.list(name)
        train_rows, held_rows = split_held_out(summaries, spec.training.holdout_every)
        live = [self.store.get(s.demo_id).demo for s in train_rows]
        held_out = [self.store.get(s.demo_id).demo for s in held_rows]
        checker = None if spec.check is None else resolve_checker(spec.check)

        def verdict(model: SkillModel) -> tuple[bool, dict[str, Any]]:
            try:
                current = self.library.current(name)
            except NotTrainedError:
                current = None
            return judge(spec, model, current, held_out, checker)

        meta = {
            "source": f"{described}; {len(live)} from the demo store",
            "n_source": len(source),
            "n_store": len(live),
            "last_demo_id": max((s.demo_id for s in summaries), default=0),
            **({"trainer": self.holder} if self.holder else {}),
        }
        with _ProgressBar(name, enabled=self.progress) as bar:
            mv = self.library.train(
                name,
                [*source, *live],
                progress=bar.show,
                spawn=self.spawn,
                judge=verdict,
                meta=meta,
                run=run,
                priority=self.priority,
            )
        state = "kept aside" if "rejected" in mv.meta else "current"
        reason = mv.meta.get("evaluation", {}).get("reason", "")
        log.info(
            "skill %s: version %d trained (%s), %s: %s (run %s)",
            name,
            mv.version,
            mv.meta["source"],
            state,
            reason,
            mv.meta["run"],
        )
        return mv


class _ProgressBar:
    """A tqdm bar fed with a training run's `Progress` events (or nothing when disabled)."""

    def __init__(self, name: str, enabled: bool) -> None:
        from tqdm import tqdm

        self._bar = tqdm(desc=f"training {name}", unit="step", disable=not enabled, leave=True)

    def __enter__(self) -> _ProgressBar:
        return self

    def __exit__(self, *_exc: object) -> None:
        self._bar.close()

    def show(self, _skill: str, event: Any) -> None:
        bar = self._bar
        if bar.total != event.total:
            bar.reset(total=event.total)
        bar.n = event.step
        loss = "" if event.loss is None else f" loss {event.loss:.4g}"
        bar.set_postfix_str(f"{event.stage}{loss}", refresh=False)
        bar.refresh()
