"""The SALiT and SALaT settings: every bad value is refused with the valid choices."""

from __future__ import annotations

import subprocess
import sys

import pytest

from salat_service.errors import ConfigError
from salat_service.models import make_model
from salat_service.models.salat_config import SALaTConfig, SALiTConfig


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("attention_input", "pixels", "geometry, means, means"),
        ("sample_source", "magic", "empirical, prior"),
        ("flow_standardise", "none", "global, per_step"),
        ("flow_scale_bound", -1.0, "non-negative"),
        ("reproduction_weight", 0.0, "positive number"),
        ("dtype", "float16", "float32, float64"),
        ("flow_blocks", 0, "positive integer"),
        ("flow_lr", -1.0, "positive number"),
        ("smoothness_weight", float("nan"), "non-negative"),
        ("seed", -3, "non-negative integer"),
        ("restarts", 0, "positive integer"),
        ("generation_attention", "soft", "hard, sharpened"),
        ("joint_epochs", -1, "joint_epochs must be a non-negative integer"),
        ("joint_temperature", 0.0, "joint_temperature must be a positive number"),
        ("time_alignment", "fast", "dtw, none"),
        ("drop_stopped_runs", 1, "drop_stopped_runs must be true or false"),
    ],
)
def test_bad_config_lists_the_valid_choices(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        SALaTConfig(**{field: value})
    with pytest.raises(ConfigError):
        make_model("salat", **{field: value})


def test_salat_settings_extend_salits() -> None:
    config = SALaTConfig(attention_epochs=7)
    assert isinstance(config, SALiTConfig) and config.attention_epochs == 7
    assert SALaTConfig().restarts == 3 and SALiTConfig().restarts == 1


def test_configs_are_checked_without_torch() -> None:
    code = (
        "import sys\n"
        "from salat_service.models.salat_config import SALaTConfig\n"
        "SALaTConfig(dtype='float64')\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
