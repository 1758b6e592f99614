"""What overlap guidance buys: pairs and their files, the runner, metrics, cache, reports."""
