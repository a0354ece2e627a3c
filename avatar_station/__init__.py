"""The remote side: job intake, perception, DMP decoding, simulation checks, learning, deployment."""
