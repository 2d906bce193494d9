"""The step listener, run, risk log, sweeps, the demo and plugin evaluation."""
