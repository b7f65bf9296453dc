"""jaxplan: sample-conditioned differentiable planning in JAX."""
__version__ = "0.1.0"
