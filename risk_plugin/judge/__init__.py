"""Judging: how a model and its warnings are scored (risk logs against the truth, baselines beside the
DPM, the warning trade-off, per-net evaluation and pooling, calibration, reports and their figures).
``risk_plugin/plugin/`` serves; this room runs it and judges what it wrote."""
