"""What scenes and builds look like: previews, shard pictures, statistics, tables."""
