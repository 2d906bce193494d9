"""PluginConfig's uncertainty fields (signals, gal_samples, image_fault, fallback) and ablate: what each refuses,
and that a saved config leaves them out at their defaults (ADDED_AT_DEFAULT) so old configs keep their bytes."""
from __future__ import annotations

import dataclasses
import json
import math

import pytest

from risk_plugin.config import from_mapping, to_dict
from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import PluginConfig

NEW = ("signals", "gal_samples", "image_fault", "fallback", "fallback_hold_s", "ablate", "brake_or_ttc_s",
       "brake_in_junction", "brake_hard", "brake_until_clear_s")


@pytest.mark.parametrize("kwargs, field, words", [
    ({"signals": ("gal_std", "nope")}, "signals", "'nope'"),
    ({"signals": "gal_std"}, "signals", "unknown signal 'g'"),  # a string is not a list of names
    ({"gal_samples": 1}, "gal_samples", "[2, 1000], got 1"),
    ({"gal_samples": 1001}, "gal_samples", "got 1001"),
    ({"gal_samples": True}, "gal_samples", "got True"),
    ({"gal_samples": 10.0}, "gal_samples", "got 10.0"),
    ({"fallback": "bogus"}, "fallback", "'bogus'"),
    ({"image_fault": "smoke"}, "image_fault", "'smoke'"),
    ({"image_fault": "drop"}, "image_fault", "'drop'"),
    ({"fallback": "ttc", "ttc_baseline": False}, "fallback", "TTC baseline"),
    ({"fallback": "ttc", "baselines": ("drac",)}, "fallback", "TTC baseline"),
    ({"ablate": ("radar", "")}, "ablate", "input groups"),
    ({"fallback_hold_s": -1.0}, "fallback_hold_s", "[0, 3600], got -1.0"),
    ({"fallback_hold_s": True}, "fallback_hold_s", "got True"),
    ({"fallback_hold_s": math.nan}, "fallback_hold_s", "got nan"),
])
def test_bad_values_are_field_errors_naming_the_field(kwargs, field, words):
    with pytest.raises(FieldError) as info:
        PluginConfig(**kwargs)
    assert info.value.field == field and info.value.owner == "PluginConfig"
    message = str(info.value)
    assert message.startswith(f"PluginConfig.{field} ") and words in message, message


def test_good_values_are_taken():
    cfg = PluginConfig(signals=("ood_hidden", "gal_std", "ood_hidden"), gal_samples=2, image_fault="drop:dash",
                       fallback="ttc")
    assert cfg.signals == ("ood_hidden", "gal_std")  # duplicates dropped, order kept
    assert (cfg.gal_samples, cfg.image_fault, cfg.fallback) == (2, "drop:dash", "ttc")
    assert PluginConfig(gal_samples=1000).gal_samples == 1000
    for fault in ("none", "dark", "blur", "noise"):
        assert PluginConfig(image_fault=fault).image_fault == fault


def test_saved_config_leaves_the_new_fields_out_at_their_defaults():
    assert set(PluginConfig.ADDED_AT_DEFAULT) == set(NEW)
    saved = to_dict(PluginConfig())
    assert not set(NEW) & set(saved)
    # every older field is still written
    assert set(saved) == {f.name for f in dataclasses.fields(PluginConfig)} - set(NEW)
    # the defaults given explicitly are still the defaults: left out too
    assert to_dict(PluginConfig(signals=(), gal_samples=10, image_fault="none", fallback="none", fallback_hold_s=2.0,
                                ablate=(), brake_or_ttc_s=None, brake_in_junction=True, brake_hard=False,
                                brake_until_clear_s=None)) == saved
    # and the old dict builds the same config
    assert from_mapping(PluginConfig, saved) == PluginConfig()


@pytest.mark.parametrize("field, value, written", [
    ("signals", ("gal_std",), ["gal_std"]),
    ("gal_samples", 20, 20),
    ("image_fault", "dark", "dark"),
    ("fallback", "ttc", "ttc"),
    ("fallback_hold_s", 0.5, 0.5),
])
def test_saved_config_holds_a_new_field_once_set(field, value, written):
    cfg = PluginConfig(**{field: value})
    saved = to_dict(cfg)
    assert saved[field] == written
    assert set(NEW) & set(saved) == {field}  # only that one
    assert json.loads(json.dumps(saved)) == saved
    assert from_mapping(PluginConfig, saved) == cfg  # round trip
