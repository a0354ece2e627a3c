"""The link between the sites: seeded delay/jitter/loss models and the store-and-forward relay."""
