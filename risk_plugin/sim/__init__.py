"""SUMO: the session, sumocfg reading, scenarios, geometry and labels, sensors, equipment, the frame loop."""
