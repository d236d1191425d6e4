"""Studies: the offline closed loop, metrics, claims, figures, linearisation, sweeps, reproduction."""
