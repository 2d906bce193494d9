"""The sensors' config check: which values pass, and the message that names the field."""
from __future__ import annotations

import math

import pytest

from risk_plugin.sim.conflict import ConflictConfig
from risk_plugin.sim.radar import RadarConfig
from risk_plugin.sim.sensors import SensorConfig


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, "5", None, True])
def test_a_positive_field_refuses_what_is_not_a_finite_number_above_zero(bad):
    for config, field in ((ConflictConfig, "horizon_s"), (RadarConfig, "range_m"), (SensorConfig, "gnss_std_m")):
        with pytest.raises(ValueError, match=rf"^{config.__name__}\.{field} must be a positive number, got "):
            config(**{field: bad})


def test_a_noise_may_be_zero_but_not_negative():
    assert RadarConfig(position_std_m=0, velocity_std_mps=0.0).position_std_m == 0
    with pytest.raises(ValueError, match=r"^RadarConfig\.velocity_std_mps must be a number >= 0, got -0.1$"):
        RadarConfig(velocity_std_mps=-0.1)
    assert ConflictConfig(range_m=1e-3, horizon_s=2, overlap_within_s=0.5).horizon_s == 2
