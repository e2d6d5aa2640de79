"""The docker benchmark runner: train each method on each experiment, score its test trajectories.

    results = run_benchmark(BenchConfig(experiments=("docker",), methods=("tpgmm",)))
    print(format_table(summarize(results)))

For every (experiment, method, seed): the model (with the settings of the experiment's
shipped skill, `skills/<experiment>`, where it is of that kind, and the seed where its
config has one) is trained on the experiment's training demonstrations (the paper's
human data when present, else the synthetic demonstrator on training-range queries), with
the strict checker on the training queries as its `score` (which of its training runs to
keep, for models with restarts), then generates the mean trajectory for each test query
(a seeded draw from the test ranges, or a file); both criteria score them. The strict
success on the training queries themselves is reported too. With `best_of = N`, models
that can sample also draw N trajectories per query and keep the one the strict criterion
prefers: that figure is reported beside the mean-trajectory one, never instead of it.
With `verified`, every test query is also answered as the service's mode `verified`
answers it without a robot (`skills.verified`: the mean, then latent draws, the shipped
skill's declared check deciding, within the service's default budget): the fraction
verified, how many verified answers the strict criterion of `core.docker` rejects when
checked again (the target is none), and the time per query.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.demos import Demonstration, stack_demos
from ..core.docker import blocked_openings, check_details
from ..core.experiments import EXPERIMENTS, Experiment, get_experiment
from ..core.queries import sample_queries
from ..errors import ConfigError, DatasetError, InputError, choices
from ..models import MODEL_KINDS, SkillModel, make_model, seed_setting
from ..skills.checkers import resolve_checker, success_rate
from ..skills.spec import CheckSpec, SkillSpec, default_skills_dir, load_skill
from ..skills.verified import (
    BudgetCaps,
    generate_verified,
    one_torch_thread,
    query_check,
    warm_draws,
)
from ..tasks.dataset import QUERIES_FILE, default_data_root, load_demo_folder, load_paper_dataset
from ..tasks.dataset import load_queries as load_query_file
from ..tasks.synthetic import synthesize

__all__ = [
    "BenchConfig",
    "Result",
    "Summary",
    "format_table",
    "pick_best",
    "run_benchmark",
    "summarize",
    "write_report",
]

# Queries of the batch whose generation latency is measured.
LATENCY_BATCH = 100


@dataclass(frozen=True)
class BenchConfig:
    """What `run_benchmark` runs.

    Attributes:
        experiments: Experiment names (keys of `EXPERIMENTS`).
        methods: Model kinds (keys of `MODEL_KINDS`).
        seeds: One run per seed: the model's seed and the seed of the test-query draw.
        n_test: Test queries drawn per seed (ignored with `test_queries`).
        train_data: A dataset root holding `<experiment folder>/`, or one folder of the
            paper's format (then only one experiment); `None`: the paper data when
            present, else the synthetic demonstrator.
        synthetic: Train on the synthetic demonstrator even where the paper data is.
        test_queries: A CSV file of query rows in the paper's column order (then only one
            experiment); `None`: seeded draws from the test ranges.
        out: Folder for trajectories, per-query success, plots and the report; `None`:
            nothing is written.
        best_of: Samples per query for the best-of-N figure; 0 turns it off.
        verified: Also answer every test query in mode `verified` (no robot).
        max_candidates: The verified queries' `max_candidates`; `None`: the service's default.
        max_compute_ms: The verified queries' `max_compute_ms`; `None`: the service's default.
        data_seed: Seed of the synthetic training data (the same for every model seed).
        latency_repeats: Calls whose median is the one-query latency.
        model_overrides: Method → config fields to override (e.g. fewer epochs).
        progress: Show a tqdm bar over (experiment, method, seed).
    """

    experiments: tuple[str, ...] = tuple(EXPERIMENTS)
    methods: tuple[str, ...] = tuple(MODEL_KINDS)
    seeds: tuple[int, ...] = (0,)
    n_test: int = 100
    train_data: Path | None = None
    synthetic: bool = False
    test_queries: Path | None = None
    out: Path | None = None
    best_of: int = 0
    verified: bool = False
    max_candidates: int | None = None
    max_compute_ms: float | None = None
    data_seed: int = 0
    latency_repeats: int = 21
    model_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    progress: bool = True

    def __post_init__(self) -> None:
        for name, valid, values in (
            ("experiment", EXPERIMENTS, self.experiments),
            ("method", MODEL_KINDS, self.methods),
        ):
            if not values:
                raise ConfigError(f"no {name} selected; valid: {choices(valid)}")
            unknown = [v for v in values if v not in valid]
            if unknown:
                raise ConfigError(f"unknown {name} {unknown[0]!r}; valid: {choices(valid)}")
        if not self.seeds or any(not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ConfigError(f"seeds must be non-negative integers, got {self.seeds!r}")
        for name in ("n_test", "latency_repeats"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ConfigError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if not isinstance(self.best_of, int) or self.best_of < 0:
            raise ConfigError(f"best_of must be a non-negative integer, got {self.best_of!r}")
        if self.synthetic and self.train_data is not None:
            raise ConfigError("choose either training data or the synthetic demonstrator")
        if self.test_queries is not None and len(self.experiments) != 1:
            raise ConfigError("a test-query file holds one experiment's columns: select one")
        BudgetCaps().budget(self.max_candidates, self.max_compute_ms)  # within the caps
        budgeted = self.max_candidates is not None or self.max_compute_ms is not None
        if budgeted and not self.verified:
            raise ConfigError("max_candidates and max_compute_ms are for the verified answers")
        unknown = [m for m in self.model_overrides if m not in MODEL_KINDS]
        if unknown:
            raise ConfigError(f"overrides for unknown method {unknown[0]!r}")


@dataclass(frozen=True)
class Result:
    """One (experiment, method, seed) run.

    Attributes:
        experiment: Experiment name.
        method: Model kind.
        seed: The run's seed.
        train_source: Where the training demonstrations came from.
        n_train: Training demonstrations.
        n_test: Test queries.
        n_blocked: Test queries no trajectory can pass (obstacle over an opening).
        paper: Success rate of the mean trajectories, paper criterion.
        strict: Success rate of the mean trajectories, strict criterion.
        best_paper: Best-of-N success rate, paper criterion (`None`: not run or the
            model cannot sample).
        best_strict: Best-of-N success rate, strict criterion.
        train_strict: Success rate of the mean trajectories on the training queries,
            strict criterion: how well the model reproduces what it was shown.
        train_s: Training time [s].
        latency_one_ms: Median generation time for one query [ms].
        latency_batch_ms: Median generation time for a batch of `LATENCY_BATCH` [ms].
        verified: Fraction of test queries answered with a verified trajectory (`None`:
            not run).
        verified_rejected: Verified answers the strict criterion rejects when checked
            again (`None`: not run).
        verified_p50_ms: Median time of a verified query [ms], whatever its answer.
        verified_p99_ms: 99th percentile of that time [ms].
        verified_candidates: Mean candidates examined per query.
        verified_ms: Time of each verified query [ms], in query order.
        verified_cpu_ms: CPU time of each verified query [ms] (its thread's): what the
            query cost whatever else the machine ran.
    """

    experiment: str
    method: str
    seed: int
    train_source: str
    n_train: int
    n_test: int
    n_blocked: int
    paper: float
    strict: float
    best_paper: float | None
    best_strict: float | None
    train_strict: float
    train_s: float
    latency_one_ms: float
    latency_batch_ms: float
    verified: float | None = None
    verified_rejected: int | None = None
    verified_p50_ms: float | None = None
    verified_p99_ms: float | None = None
    verified_candidates: float | None = None
    verified_ms: tuple[float, ...] = ()
    verified_cpu_ms: tuple[float, ...] = ()


@dataclass(frozen=True)
class Summary:
    """Results of one (experiment, method) over seeds: means and standard deviations.

    The verified figures: the fraction's mean and standard deviation, the rejected answers
    summed, and the p50 and p99 of every seed's queries pooled (time, and CPU time).
    """

    experiment: str
    method: str
    n_seeds: int
    train_source: str
    paper: tuple[float, float]
    strict: tuple[float, float]
    best_paper: tuple[float, float] | None
    best_strict: tuple[float, float] | None
    train_strict: tuple[float, float]
    train_s: float
    latency_one_ms: float
    latency_batch_ms: float
    verified: tuple[float, float] | None = None
    verified_rejected: int | None = None
    verified_p50_ms: float | None = None
    verified_p99_ms: float | None = None
    verified_cpu_p50_ms: float | None = None
    verified_cpu_p99_ms: float | None = None


def pick_best(
    experiment: str | Experiment, candidates: np.ndarray, queries: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Choose per query the candidate the strict criterion prefers.

    A candidate passing strict beats one passing only the paper criterion, which beats
    one passing neither; ties go to the first.

    Args:
        experiment: The experiment or its name.
        candidates: `(M, S, T, 2)` S candidate trajectories per query [unit].
        queries: `(M, width)` query rows.

    Returns:
        `(M, T, 2)` the chosen trajectories and `(M,)` their candidate indices.
    """
    m, s = candidates.shape[:2]
    flat = candidates.reshape(m * s, *candidates.shape[2:])
    d = check_details(experiment, flat, np.repeat(queries, s, axis=0))
    score = (2 * d["strict"].astype(int) + d["paper"].astype(int)).reshape(m, s)
    index = score.argmax(axis=1)
    return candidates[np.arange(m), index], index


def _training_data(exp: Experiment, cfg: BenchConfig) -> tuple[list[Demonstration], str]:
    """Training demonstrations and a description of their source."""
    if cfg.train_data is not None:
        root = Path(cfg.train_data)
        if (root / QUERIES_FILE).is_file():
            if len(cfg.experiments) != 1:
                raise ConfigError(
                    f"{root} is one dataset folder: select one experiment, or give the root "
                    f"holding {', '.join(e.folder for e in EXPERIMENTS.values())}/"
                )
            demos = load_demo_folder(root, exp)
            return demos, f"{root}: {len(demos)} demonstrations"
        if not (root / exp.folder).is_dir():
            raise DatasetError(
                f"{root}: neither a dataset folder (with {QUERIES_FILE}) "
                f"nor a root holding {exp.folder}/"
            )
        demos = load_paper_dataset(exp, root)
        return demos, f"{root / exp.folder}: first {len(demos)} demonstrations"
    root = None if cfg.synthetic else default_data_root()
    if root is not None:
        demos = load_paper_dataset(exp, root)
        return demos, f"salat-paper ({root / exp.folder}): {len(demos)} human demonstrations"
    n = exp.n_paper_train
    queries = sample_queries(exp, "train", n, seed=cfg.data_seed)
    demos = synthesize(exp, queries, seed=cfg.data_seed)
    return demos, f"synthetic: {n} demonstrations on training-range queries (seed {cfg.data_seed})"


def _spec_for(spec: SkillSpec, method: str, seed: int, overrides: Mapping[str, Any]) -> SkillSpec:
    """The skill trained as `method`: the spec's settings where it is its own kind, the seed."""
    return spec.trained_as(method, {**seed_setting(method, seed), **overrides})


def _shipped(exp: Experiment) -> SkillSpec:
    """The experiment's shipped skill (`skills/<experiment>`).

    Raises:
        ConfigError: The shipped skill is missing or invalid (the message names the file).
    """
    return load_skill(default_skills_dir() / exp.name)


def _make(exp: Experiment, method: str, seed: int, overrides: Mapping[str, Any]) -> SkillModel:
    """A new model as the experiment's shipped skill trains it."""
    spec = _spec_for(_shipped(exp), method, seed, overrides)
    return make_model(method, **spec.model.settings)


@dataclass(frozen=True)
class _Verified:
    """Every test query answered in mode `verified`.

    Attributes:
        trajectories: `(N, T, D)` the verified answers, NaN rows where none was found.
        records: Per query: `verified`, `candidates`, `compute_ms`, and for a failure
            `stopped` and the `failures` counts.
        strict: `(N,)` the strict criterion of `core.docker` on the verified answers
            (False where none).
    """

    trajectories: np.ndarray
    records: list[dict[str, Any]]
    strict: np.ndarray


def _answer_verified(
    exp: Experiment, model: SkillModel, queries: np.ndarray, seed: int, cfg: BenchConfig
) -> _Verified:
    """Answer each query as the service's `verified` mode does without a robot.

    Every query is seeded with the run's seed, as a server's requests all are by default
    (so the model's kept draws serve them all), and those draws are made first, as a
    server makes them before a version serves (`warm_draws`); the budget is the
    configuration's, by default the service's.
    """
    spec = _shipped(exp)
    budget = BudgetCaps().budget(cfg.max_candidates, cfg.max_compute_ms)
    one_torch_thread()  # as a server's workers compute
    warm_draws(model, seed=seed, candidates=budget.max_candidates)
    found = np.full((len(queries), exp.n_steps, exp.task.dim), np.nan)
    records = []
    for i, row in enumerate(queries):
        params = {k: v[0] for k, v in exp.task.split_row(row[None]).items()}
        started, cpu = time.perf_counter(), time.thread_time()
        A, b = exp.task.frames_from_params(params)
        result = generate_verified(
            model,
            A,
            b,
            query_check(spec, params),
            budget=budget,
            seed=seed,
            n_steps=exp.n_steps,
            started=started,
        )
        record: dict[str, Any] = {
            "verified": result.verified,
            "candidates": result.candidates,
            "compute_ms": (time.perf_counter() - started) * 1e3,
            "cpu_ms": (time.thread_time() - cpu) * 1e3,
        }
        if result.verified:
            found[i] = result.candidate.trajectory
        else:
            record.update(stopped=result.stopped, failures=result.failures)
        records.append(record)
    verified = np.array([r["verified"] for r in records], dtype=bool)
    strict = np.zeros(len(queries), dtype=bool)
    if verified.any():
        strict[verified] = check_details(exp, found[verified], queries[verified])["strict"]
    return _Verified(found, records, strict)


def _median_ms(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up: first-call allocations and lazy imports are not latency
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _rate(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else 0.0


def _run_one(
    exp: Experiment,
    method: str,
    seed: int,
    demos: list[Demonstration],
    source: str,
    cfg: BenchConfig,
) -> Result:
    traj, params = stack_demos(demos, exp.n_steps)
    A, b = exp.task.frames_from_params(params)
    model = _make(exp, method, seed, cfg.model_overrides.get(method, {}))
    score = success_rate(
        resolve_checker(CheckSpec(f"docker:{exp.name}")), exp.task.join_rows(params)
    )
    t0 = time.perf_counter()
    model.fit(traj, A, b, score=score)
    train_s = time.perf_counter() - t0
    train_strict = score(model.generate(A, b, n_steps=exp.n_steps).trajectories)

    if cfg.test_queries is not None:
        queries = load_query_file(cfg.test_queries, exp)
    else:
        queries = sample_queries(exp, "test", cfg.n_test, seed)
    A_q, b_q = exp.task.frames_from_params(queries)
    gen = model.generate(A_q, b_q, n_steps=exp.n_steps)
    details = check_details(exp, gen.trajectories, queries)

    best = None
    if cfg.best_of:
        try:
            samples = model.sample(A_q, b_q, cfg.best_of, seed=seed, n_steps=exp.n_steps)
        except InputError:
            samples = None  # this kind generates the mean only
        if samples is not None:
            chosen, index = pick_best(exp, samples.trajectories, queries)
            best = (chosen, index, check_details(exp, chosen, queries))

    verified = _answer_verified(exp, model, queries, seed, cfg) if cfg.verified else None

    one = _median_ms(lambda: model.generate(A_q[:1], b_q[:1]), cfg.latency_repeats)
    rows = np.resize(np.arange(len(queries)), LATENCY_BATCH)
    A_batch, b_batch = A_q[rows], b_q[rows]
    batch = _median_ms(lambda: model.generate(A_batch, b_batch), max(3, cfg.latency_repeats // 4))

    blocked = np.zeros(len(queries), bool)
    for v in blocked_openings(exp, queries).values():
        blocked |= v
    result = Result(
        experiment=exp.name,
        method=method,
        seed=seed,
        train_source=source,
        n_train=len(demos),
        n_test=len(queries),
        n_blocked=int(blocked.sum()),
        paper=_rate(details["paper"]),
        strict=_rate(details["strict"]),
        best_paper=None if best is None else _rate(best[2]["paper"]),
        best_strict=None if best is None else _rate(best[2]["strict"]),
        train_strict=train_strict,
        train_s=train_s,
        latency_one_ms=one,
        latency_batch_ms=batch,
        **({} if verified is None else _verified_figures(verified)),
    )
    if cfg.out is not None:
        _write_case(Path(cfg.out), exp, result, queries, gen, details, best, verified)
    return result


def _verified_figures(v: _Verified) -> dict[str, Any]:
    """The `Result` fields of the verified answers."""
    ok = np.array([r["verified"] for r in v.records], dtype=bool)
    ms = [r["compute_ms"] for r in v.records]
    p50, p99 = np.percentile(ms, [50, 99])
    return {
        "verified": _rate(ok),
        "verified_rejected": int((ok & ~v.strict).sum()),
        "verified_p50_ms": float(p50),
        "verified_p99_ms": float(p99),
        "verified_candidates": float(np.mean([r["candidates"] for r in v.records])),
        "verified_ms": tuple(float(x) for x in ms),
        "verified_cpu_ms": tuple(float(r["cpu_ms"]) for r in v.records),
    }


def _write_case(
    out: Path,
    exp: Experiment,
    result: Result,
    queries: np.ndarray,
    gen: Any,
    details: dict[str, np.ndarray],
    best: tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None,
    verified: _Verified | None = None,
) -> None:
    """Trajectories, per-query success and plots of one run under `out/<exp>/<method>/seed<k>/`.

    With verified answers also `verified_trajectories.npy` (NaN rows where none was
    found) and `verified.json` (per query: verified or the failure counts, candidates,
    compute time, and the strict criterion's verdict on the answer).
    """
    from .plots import plot_attention, plot_cases

    folder = out / exp.name / result.method / f"seed{result.seed}"
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "trajectories.npy", gen.trajectories)
    np.savetxt(folder / "queries.csv", queries, delimiter=",", fmt="%.6f")
    per_query: dict[str, Any] = {
        "experiment": exp.name,
        "method": result.method,
        "seed": result.seed,
        "columns": list(exp.columns),
        "paper": details["paper"].tolist(),
        "strict": details["strict"].tolist(),
        "conditions": {k: v.tolist() for k, v in details.items() if k not in ("paper", "strict")},
        "best_of": None,
    }
    title = f"{exp.name} / {result.method} / seed {result.seed}"
    plot_cases(
        exp,
        gen.trajectories,
        queries,
        details["strict"],
        folder / "cases.png",
        title=f"{title}: strict {result.strict:.2f}, paper {result.paper:.2f}",
    )
    if gen.attention is not None:
        plot_attention(gen.attention, exp.task.names, folder / "attention.png", title=title)
    if best is not None:
        chosen, index, best_details = best
        np.save(folder / "best_of_trajectories.npy", chosen)
        per_query["best_of"] = {
            "index": index.tolist(),
            "paper": best_details["paper"].tolist(),
            "strict": best_details["strict"].tolist(),
        }
        plot_cases(
            exp,
            chosen,
            queries,
            best_details["strict"],
            folder / "best_of_cases.png",
            title=f"{title}: best of N, strict {result.best_strict:.2f}",
        )
    (folder / "success.json").write_text(json.dumps(per_query, indent=1))
    if verified is not None:
        np.save(folder / "verified_trajectories.npy", verified.trajectories)
        records = [
            {**r, "strict": bool(s)} for r, s in zip(verified.records, verified.strict, strict=True)
        ]
        (folder / "verified.json").write_text(
            json.dumps({"columns": list(exp.columns), "queries": records}, indent=1)
        )


def run_benchmark(cfg: BenchConfig) -> list[Result]:
    """Run every (experiment, method, seed) of `cfg`.

    With `cfg.out`, each run's trajectories, per-query success and plots are written
    under `out/<experiment>/<method>/seed<k>/`; `write_report` adds the summary.

    Returns:
        One `Result` per run, in experiment, method, seed order.

    Raises:
        ConfigError, DatasetError, InputError: Bad configuration or data.
    """
    from tqdm import tqdm

    runs = [(e, m, s) for e in cfg.experiments for m in cfg.methods for s in cfg.seeds]
    data: dict[str, tuple[list[Demonstration], str]] = {}
    results = []
    with tqdm(runs, desc="bench docker", unit="run", disable=not cfg.progress) as bar:
        for name, method, seed in bar:
            bar.set_postfix_str(f"{name} {method} seed {seed}")
            exp = get_experiment(name)
            if name not in data:
                data[name] = _training_data(exp, cfg)
            results.append(_run_one(exp, method, seed, *data[name], cfg))
    return results


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values))


def summarize(results: Sequence[Result]) -> list[Summary]:
    """Aggregate results over seeds, per (experiment, method), in first-seen order."""
    groups: dict[tuple[str, str], list[Result]] = {}
    for r in results:
        groups.setdefault((r.experiment, r.method), []).append(r)
    out = []
    for (name, method), rs in groups.items():
        has_best = all(r.best_paper is not None for r in rs)
        out.append(
            Summary(
                experiment=name,
                method=method,
                n_seeds=len(rs),
                train_source=rs[0].train_source,
                paper=_mean_std([r.paper for r in rs]),
                strict=_mean_std([r.strict for r in rs]),
                best_paper=_mean_std([r.best_paper for r in rs]) if has_best else None,
                best_strict=_mean_std([r.best_strict for r in rs]) if has_best else None,
                train_strict=_mean_std([r.train_strict for r in rs]),
                train_s=float(np.mean([r.train_s for r in rs])),
                latency_one_ms=float(np.median([r.latency_one_ms for r in rs])),
                latency_batch_ms=float(np.median([r.latency_batch_ms for r in rs])),
                **_verified_summary(rs),
            )
        )
    return out


def _verified_summary(rs: Sequence[Result]) -> dict[str, Any]:
    """The `Summary` fields of the runs' verified answers (none unless every run has them)."""
    if any(r.verified is None for r in rs):
        return {}
    p50, p99 = np.percentile([ms for r in rs for ms in r.verified_ms], [50, 99])
    cpu50, cpu99 = np.percentile([ms for r in rs for ms in r.verified_cpu_ms], [50, 99])
    return {
        "verified": _mean_std([r.verified for r in rs]),
        "verified_rejected": sum(r.verified_rejected for r in rs),
        "verified_p50_ms": float(p50),
        "verified_p99_ms": float(p99),
        "verified_cpu_p50_ms": float(cpu50),
        "verified_cpu_p99_ms": float(cpu99),
    }


def _pm(x: tuple[float, float] | None) -> str:
    return "–" if x is None else f"{x[0]:.2f} ± {x[1]:.2f}"


def format_table(summaries: Sequence[Summary], best_of: int = 0) -> str:
    """A Markdown table of summaries (success mean ± std over seeds, timings).

    With verified answers, columns of them: the fraction verified, the verified answers
    the strict criterion rejects, and the p50 / p99 time and CPU time per query.
    """
    best = f"best-of-{best_of} paper / strict" if best_of else "best-of-N paper / strict"
    head = [
        "experiment",
        "method",
        "seeds",
        "paper",
        "strict",
        best,
        "training queries (strict)",
        "train [s]",
        "1 query [ms]",
        f"{LATENCY_BATCH} queries [ms]",
    ]
    with_verified = any(s.verified is not None for s in summaries)
    if with_verified:
        head += ["verified (strict-rejected)", "verified p50 / p99 [ms]", "CPU p50 / p99 [ms]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        both = "–" if s.best_paper is None else f"{_pm(s.best_paper)} / {_pm(s.best_strict)}"
        cells = [
            s.experiment,
            s.method,
            str(s.n_seeds),
            _pm(s.paper),
            _pm(s.strict),
            both,
            _pm(s.train_strict),
            f"{s.train_s:.1f}",
            f"{s.latency_one_ms:.2f}",
            f"{s.latency_batch_ms:.1f}",
        ]
        if with_verified and s.verified is None:
            cells += ["–"] * 3
        elif with_verified:
            cells += [
                f"{_pm(s.verified)} ({s.verified_rejected})",
                f"{s.verified_p50_ms:.1f} / {s.verified_p99_ms:.1f}",
                f"{s.verified_cpu_p50_ms:.1f} / {s.verified_cpu_p99_ms:.1f}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(
    results: Sequence[Result], out: str | os.PathLike[str], *, command: str = "", best_of: int = 0
) -> None:
    """Write `results.md` (table and data sources) and `results.json` (every run) into `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = summarize(results)
    sources = {s.experiment: s.train_source for s in summaries}
    md = []
    if command:
        md += [f"`{command}`", ""]
    md += [format_table(summaries, best_of), "", "Training data:"]
    md += [f"- {name}: {src}" for name, src in sources.items()]
    # The test set depends on experiment and seed only: count it once per pair.
    blocked = {(r.experiment, r.seed): (r.n_blocked, r.n_test) for r in results}
    notes = [f"- {e}, seed {s}: {n} of {t}" for (e, s), (n, t) in blocked.items() if n]
    if notes:
        md += ["", "Test queries that no trajectory can pass (the obstacle covers an opening):"]
        md += notes
    write_results(out, md, command, results, summaries)


def write_results(
    out: Path, md: list[str], command: str | None, results: list[Any], summaries: list[Any]
) -> None:
    """Write `results.md` (the lines `md`) and `results.json` (runs and summaries) to `out`."""
    (out / "results.md").write_text("\n".join(md) + "\n")
    payload = {
        "command": command,
        "runs": [dataclasses.asdict(r) for r in results],
        "summary": [dataclasses.asdict(s) for s in summaries],
    }
    (out / "results.json").write_text(json.dumps(payload, indent=1, allow_nan=False) + "\n")
