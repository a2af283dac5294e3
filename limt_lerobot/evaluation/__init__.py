"""Measuring policies: rollouts and success, learning diagnostics, the paper's comparisons, figures."""
