"""The settings of the SALiT and SALaT models, validated, with their valid choices.

Every default's docstring gives the benchmark figures it was chosen by (docker benchmark,
paper data, seeds as stated); the models are in `salit.py` and `salat.py`. This module
does not import torch: a config can be checked without it (`dtype` names a torch dtype).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ConfigError, choices

__all__ = [
    "ATTENTION_INPUTS",
    "DTYPES",
    "GENERATION_ATTENTIONS",
    "SAMPLE_SOURCES",
    "STANDARDISATIONS",
    "TIME_ALIGNMENTS",
    "SALaTConfig",
    "SALiTConfig",
]

ATTENTION_INPUTS = ("means", "geometry", "means+geometry")
GENERATION_ATTENTIONS = ("hard", "sharpened")
DTYPES = ("float32", "float64")  # names of torch dtypes (`training.torch_dtype`)
SAMPLE_SOURCES = ("empirical", "prior")
STANDARDISATIONS = ("global", "per_step")
TIME_ALIGNMENTS = ("none", "dtw")


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class SALiTConfig:
    """Settings of a SALiT model (and the attention part of SALaT).

    The defaults come from the docker benchmark (paper data, models trained with seeds
    0, 1, 2, each scored on that seed's 100 test queries): with the unit-free reproduction
    cost, weights 10 (reproduction) and 1 (smoothness) were best on docker-obstacle among
    reproduction 10–3000 × smoothness 0.3–10 (smoothness 10 flattens the attention, success
    ≤ 0.2); sharpening 2 / 4 / 8 / 16 gave docker 0.52 / 0.54 / 0.54 / 0.56 and
    docker-obstacle 0.48 / 0.53 / 0.55 / 0.54 (one training run each), and with SALaT's
    3 restarts 8 / 16 gave docker 0.58 / 0.60, docker-obstacle 0.49 / 0.50 and tunnel
    0.10 / 0.13; the `"geometry"` inputs gave 0.48–0.50 on docker-obstacle against
    0.57–0.59 for `"means"`.

    Attributes:
        attention_input: What the attention network reads at each step: `"means"` (the
            frames' mean trajectories, latent for SALaT and local for SALiT, so the weights
            depend on time only: the paper), `"geometry"` (distances between the frames'
            generated points and origins in the query, invariant to a rigid motion of the
            whole scene) or `"means+geometry"`.
        attention_hidden: GRU units per direction of the attention network.
        attention_epochs: Most full-batch epochs of attention training.
        attention_lr: Initial Adam learning rate of the attention (cosine decay to 1 %).
        reproduction_weight: Weight of the variance-weighted reproduction cost, which is
            unit-free (the demonstrations' spread divides it), so this weight means the
            same for a skill in metres or in centimetres.
        entropy_weight: Weight of the per-step attention entropy cost.
        diversity_weight: Weight of `log K − H(time-averaged attention)`. At 10 it holds
            each frame near an equal share of the steps; the tunnel skill sets 1 (with
            reproduction 30), which lets its start frame lead the whole way back into the
            docker (`skills/docker_obstacle_tunnel/skill.toml`).
        smoothness_weight: Weight of the attention smoothness cost.
        sharpen: Inverse temperature applied to the attention at generation (1 = none)
            when `generation_attention` is `"sharpened"`.
        generation_attention: How the trained attention weighs the frames at generation:
            `"hard"` (each step follows its most attended frame alone, the limit of
            sharpening) or `"sharpened"` (weights ∝ a^sharpen). Under any finite
            sharpening a frame whose point is far from the followed one still pulls by
            its weight × that distance, and the docker slot and the tunnel corridor are
            only 1.8 wide. The same trained SALaT models (seeds 0–2, each scored on test
            seeds 0–2) gave with sharpening 16 / hard: tunnel 0.22 / 0.32, 0.00 / 0.00
            and 0.19 / 0.35 (the collisions with the start docker and the tunnel's bars
            fell), docker-obstacle 0.50 / 0.50 and docker 0.58 / 0.57 on average. The
            profile_transfer skill keeps `"sharpened"`: hard gave it 0.03 mean-trajectory
            success against 0.09 (`salat bench profile`).
        handover_steps: With hard attention, the width of the cross-fade that spreads
            each handover from one frame to the next (`attention.cross_fade`: the
            weights follow an S-curve between the two frames over `2 * handover_steps
            - 1` steps); 1 switches in one step, and the path jumps from one frame's
            point to the other's: on the docker test queries by 16 units at the median
            (31 at most; the paths move 0.5 units a step elsewhere), which the Panda
            follows on 3 of 100 (the IK falls behind at the jump or a joint breaks its
            acceleration limit). Chosen on the seed-0 SALaT models of docker and
            docker-obstacle (W: strict success, queries whose mean passes Panda's IK
            and limits, of 100): docker 1: 0.64, 3; 2: 0.62, 52; 3: 0.62, 90; 4: 0.63,
            100; 5: 0.60, 100; docker-obstacle 1: 0.52, 14; 3: 0.54, 100; 4: 0.56, 100;
            6: 0.52, 100. The benchmark's figures are in docs/benchmarks.md
            ("Handovers").
        patience: Stop a training stage after this many epochs without a relative loss
            improvement of `tol`.
        tol: Relative loss improvement that counts as progress.
        dtype: Torch dtype of training, `"float32"` or `"float64"`; a docker-obstacle
            flow epoch cost 27 ms in float32 and 36 ms in float64 (one thread).
        threads: Torch threads used while training. One by default: these networks are
            so small that a second thread only adds synchronisation, and on a shared
            2-core machine two threads made a flow epoch 20× slower (535 ms vs 27 ms).
        restarts: Training runs, each from its own seed (`restart_seed`). The model keeps
            the run whose mean trajectories for the training queries rate best by the
            `score` given to `fit` (a skill's checker), the one nearest the
            demonstrations among equals or without a score: training data only. Runs
            differ where training finds different local optima: the flows' mean latent
            sometimes decodes away from every demonstration. The runs train together,
            each stage of all of them as one batched model, each run stopping on its own
            loss: as each would train alone, up to float rounding (docs/benchmarks.md,
            "Training speed").
        time_alignment: `"dtw"` aligns the demonstrations in time before training, by
            dynamic time warping in all frames at once (`alignment.py`), so that each
            step holds one phase of the task; `"none"` trains on them as recorded (the
            paper, the default). SALaT on seeds 0-2 / 3-5 (README, "Time alignment"):
            docker-obstacle 0.57 / 0.61 against 0.50 / 0.53, the tunnel 0.42 / 0.43
            against 0.36 / 0.50 (0.43 both over the six, with a narrower spread), so
            both skills set `"dtw"`; docker 0.58 / 0.63 against 0.61 / 0.63, so the
            docker skill trains on the demonstrations as recorded.
        seed: Seed of the weight initialisation.
    """

    attention_input: str = "means"
    attention_hidden: int = 16
    attention_epochs: int = 1500
    attention_lr: float = 1e-2
    reproduction_weight: float = 10.0
    entropy_weight: float = 1.0
    diversity_weight: float = 10.0
    smoothness_weight: float = 1.0
    sharpen: float = 16.0
    generation_attention: str = "hard"
    handover_steps: int = 4
    patience: int = 100
    tol: float = 1e-4
    dtype: str = "float32"
    threads: int = 1
    restarts: int = 1
    time_alignment: str = "none"
    seed: int = 0

    def __post_init__(self) -> None:
        _require(
            self.attention_input in ATTENTION_INPUTS,
            f"unknown attention_input {self.attention_input!r}; valid: {choices(ATTENTION_INPUTS)}",
        )
        _require(
            self.generation_attention in GENERATION_ATTENTIONS,
            f"unknown generation_attention {self.generation_attention!r}; "
            f"valid: {choices(GENERATION_ATTENTIONS)}",
        )
        _require(self.dtype in DTYPES, f"unknown dtype {self.dtype!r}; valid: {choices(DTYPES)}")
        _require(
            self.time_alignment in TIME_ALIGNMENTS,
            f"unknown time_alignment {self.time_alignment!r}; valid: {choices(TIME_ALIGNMENTS)}",
        )
        for name in (
            "attention_hidden",
            "attention_epochs",
            "handover_steps",
            "patience",
            "threads",
            "restarts",
        ):
            value = getattr(self, name)
            _require(
                isinstance(value, int) and value >= 1,
                f"{name} must be a positive integer, got {value!r}",
            )
        for name in ("attention_lr", "reproduction_weight", "sharpen"):
            value = getattr(self, name)
            _require(
                isinstance(value, int | float) and math.isfinite(value) and value > 0,
                f"{name} must be a positive number, got {value!r}",
            )
        for name in ("entropy_weight", "diversity_weight", "smoothness_weight", "tol"):
            value = getattr(self, name)
            _require(
                isinstance(value, int | float) and math.isfinite(value) and value >= 0,
                f"{name} must be a non-negative number, got {value!r}",
            )
        _require(
            isinstance(self.seed, int) and self.seed >= 0,
            f"seed must be a non-negative integer, got {self.seed!r}",
        )


@dataclass(frozen=True)
class SALaTConfig(SALiTConfig):
    """Settings of a SALaT model: SALiT's, and the flows', prior's and sampling's.

    Measured for the defaults (as in `SALiTConfig`): `"global"` standardisation gave
    docker-obstacle 0.57 / 0.00 / 0.00 over seeds 0 / 1 / 2 (the inverse of the mean latent
    left the demonstrations at steps where they agree, e.g. the tunnel's start point 34
    units off), `"per_step"` 0.46 ± 0.10, and with the log-scale bound 2 0.53 ± 0.07.
    Bounding the shifts as well gave 0.00. The paper's prior length scale of 2 steps is
    kept: 5 gave 0.55 on docker-obstacle but 0.00 on the tunnel, 10 gave 0.00. Best of 16
    samples: the empirical latent spread at scale 1 beat scale 0.5 and the GP prior
    (docker 0.94 against 0.85 / 0.92, docker-obstacle 0.94 against 0.89 / 0.89).

    Restarts: single runs differ a lot by seed. Over seeds 0–11, one docker-obstacle run
    scored 0.00 on its test draw and 0.00 on its own training queries, the other 11
    scored 0.47–0.65; on the tunnel 10 of 12 runs scored 0.00 on both and the other two
    0.16 and 0.21 (sharpening 8). Three runs rated by the strict checker on the training
    queries, with the default sharpening 16, gave docker 0.60 ± 0.03, docker-obstacle
    0.50 ± 0.02 and tunnel 0.13 ± 0.09 over seeds 0–2 (README).

    Attributes:
        attention_epochs: SALiT's, with a default of 300 instead of 1500: after the flows,
            the attention's loss settles within a few hundred epochs, and generation
            hands over between frames at the same steps whether it stops there or runs on
            to its patience (most of 1500). `salat bench docker` (each experiment) and
            `salat bench profile` wrote the same trajectory files with 300 as with 1500 on
            seeds 0–2 and 9–11, bar one verified answer of profile_transfer's seed 10 and
            the tunnel's seeds 9 and 11, whose success moved by −0.02 to +0.08
            (docs/benchmarks.md, "Shorter attention stages").
        flow_blocks: Coupling blocks per frame's flow (the paper: 1).
        flow_hidden: GRU units per direction of each s/t network.
        flow_epochs: Most full-batch epochs of flow training.
        flow_lr: Initial Adam learning rate of the flows (cosine decay to 1 %).
        flow_standardise: The fixed affine map in front of each flow: `"per_step"`
            (each time step and coordinate to zero mean and unit spread over the
            demonstrations) or `"global"` (each coordinate over all steps).
        flow_scale_bound: Squash each coupling log-scale into `(−b, b)` with
            `b · tanh(s / b)`; 0 leaves it free.
        prior_length_scale: SE kernel length scale of the latent prior [time steps].
        prior_sigma_f: SE kernel amplitude.
        prior_noise: Variance added to the kernel's diagonal.
        sample_source: Where `sample` draws latent deviations from the mean latent:
            `"empirical"` (a Gaussian with the demonstrations' latent covariance) or
            `"prior"` (the GP prior).
        sample_scale: Factor on those deviations.
        joint_epochs: Most epochs of the joint stage after the restarts (0: none, as in
            the paper): the kept run's flows are fine-tuned on their negative
            log-likelihood plus `reproduction_weight` × a soft minimum over the
            demonstrations of the reproduction cost of the mean trajectories under the
            trained attention as generation weighs it (held fixed). Flows are otherwise
            trained alone, so nothing makes the frame each step follows decode its mean
            latent where the demonstrations are; the soft minimum (not the mean) lets it
            follow some of them, one mode, instead of the average of two that passes
            through the obstacle. The fine-tuned flows are kept unless they rate lower on
            the training queries (`score`). Applied to six saved tunnel models (scored on
            test draws 0–2), it turned four at 0.00 into 0.22 / 0.30 / 0.36 / 0.01 and two
            good ones from 0.32 / 0.35 into 0.25 / 0.33 (the second rated lower: refused);
            two docker-obstacle models moved by at most 0.01 on average. The mean instead
            of the soft minimum sent every docker-obstacle model through the obstacle
            (0.00). In the benchmark (seeds 0–2): tunnel 0.22 → 0.27, docker 0.59 → 0.61,
            docker-obstacle 0.50 → 0.50, training +39 / +8 / +9 s.
        joint_lr: Initial Adam learning rate of the joint stage (cosine decay to 1 %).
        joint_temperature: Temperature of that soft minimum, in units of the unit-free
            reproduction cost (a demonstration's cost is about 0.005–0.05): small values
            follow the best reproduced demonstrations, large ones all of them.
        drop_stopped_runs: In the flow stage, take a run that has stopped out of the
            batch (`training.train`'s `narrow`), so that the epochs after cost only the
            runs still training; `False` keeps it in the batch until the last stops.
            It moves the models by float rounding only. Docker trained in 13.8 s instead
            of 14.2–17.0 and profile_transfer in 37.9 s instead of 41.1–44.0 at the same
            success; the tunnel lost best-of-16 (0.69 against 0.75) and keeps it off
            (docs/benchmarks.md, "A stopped run leaves the batch").
    """

    attention_epochs: int = 300
    flow_blocks: int = 1
    flow_hidden: int = 20
    flow_epochs: int = 3000
    flow_lr: float = 1e-2
    flow_standardise: str = "per_step"
    flow_scale_bound: float = 2.0
    prior_length_scale: float = 2.0
    prior_sigma_f: float = 1.0
    prior_noise: float = 0.1
    sample_source: str = "empirical"
    sample_scale: float = 1.0
    joint_epochs: int = 300
    joint_lr: float = 3e-3
    joint_temperature: float = 0.002
    restarts: int = 3
    drop_stopped_runs: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(
            isinstance(self.drop_stopped_runs, bool),
            f"drop_stopped_runs must be true or false, got {self.drop_stopped_runs!r}",
        )
        for name in ("flow_blocks", "flow_hidden", "flow_epochs"):
            value = getattr(self, name)
            _require(
                isinstance(value, int) and value >= 1,
                f"{name} must be a positive integer, got {value!r}",
            )
        _require(
            isinstance(self.joint_epochs, int) and self.joint_epochs >= 0,
            f"joint_epochs must be a non-negative integer, got {self.joint_epochs!r}",
        )
        for name in (
            "flow_lr",
            "prior_length_scale",
            "prior_sigma_f",
            "prior_noise",
            "joint_lr",
            "joint_temperature",
        ):
            value = getattr(self, name)
            _require(
                isinstance(value, int | float) and math.isfinite(value) and value > 0,
                f"{name} must be a positive number, got {value!r}",
            )
        _require(
            self.flow_standardise in STANDARDISATIONS,
            f"unknown flow_standardise {self.flow_standardise!r}; "
            f"valid: {choices(STANDARDISATIONS)}",
        )
        _require(
            isinstance(self.flow_scale_bound, int | float)
            and math.isfinite(self.flow_scale_bound)
            and self.flow_scale_bound >= 0,
            f"flow_scale_bound must be a non-negative number, got {self.flow_scale_bound!r}",
        )
        _require(
            self.sample_source in SAMPLE_SOURCES,
            f"unknown sample_source {self.sample_source!r}; valid: {choices(SAMPLE_SOURCES)}",
        )
        _require(
            isinstance(self.sample_scale, int | float)
            and math.isfinite(self.sample_scale)
            and self.sample_scale >= 0,
            f"sample_scale must be a non-negative number, got {self.sample_scale!r}",
        )
