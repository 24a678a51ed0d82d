"""Awareness diagnostics: probes reading the hidden target from frozen PreCo states or from
the raw sensors (the baselines), and the per-timestep statistics and figures of Fig. 4."""
