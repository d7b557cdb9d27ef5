"""Analysis of recorded sweeps: rates, intervals, the z–θ law, figures, tables, reports, status."""
