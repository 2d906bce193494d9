"""risk-plugin: Bayesian collision-risk prediction for SUMO co-simulation.

Nothing is imported or started here: simulators and torch load only where a stage needs them.
"""
from __future__ import annotations

__version__ = "0.1.0"
