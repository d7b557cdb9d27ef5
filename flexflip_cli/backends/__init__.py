"""Device protocols and their real and mock implementations."""
