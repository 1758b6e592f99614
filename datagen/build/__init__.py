"""A build: scenes -> shards, resumable, locally or on Ray, to a folder or a bucket."""
