"""Task functions: instance (+ rng) -> source text, target text and visual inputs."""
