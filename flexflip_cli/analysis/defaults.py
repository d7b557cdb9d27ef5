"""Defaults of the paper's analysis, in a module light enough for the CLI to import at start-up."""

DEFAULT_THRESHOLD = 0.6   # the paper's 3 of 5
DEFAULT_X_FRACTION = 0.7  # an x stays in the interval while its feasible count ≥ 70 % of the best
