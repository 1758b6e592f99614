"""Which image pairs to match: retrieval, predicted overlap, covisibility."""
