"""The part-based graph VAE: Chebyshev convolutions, sampling layers, checkpoints."""
