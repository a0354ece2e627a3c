"""The operator side: device stream, local model, demonstration encoding, jobs sent over the link."""
