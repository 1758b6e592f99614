"""The shard format: pair records, their checks, shard and image reading, object stores."""
