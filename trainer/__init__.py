"""Offline side of motiond: motion-capture readers, latent spaces, ``describe``."""
