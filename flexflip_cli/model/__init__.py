"""The band model of P(success | x, z, θ): one likelihood, its posterior and what it says (law, x interval)."""
