"""pybullet rendering bridge: mirrors SUMO vehicles into a pybullet scene and renders ego cameras.

Imports pybullet, numpy and sumolib only (never libsumo, traci or torch); nothing runs at import.
"""
from __future__ import annotations
