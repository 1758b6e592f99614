"""Named pipelines from ``pipelines.yaml``: settings for a source and its stages."""

from __future__ import annotations

from pathlib import Path

import yaml

from datagen.errors import BadInputError

FILENAME = "pipelines.yaml"


def find_pipelines_file(explicit: str | Path | None = None) -> Path:
    """``explicit``, else ``./pipelines.yaml``, else the one beside the package sources."""
    candidates = (
        [Path(explicit)] if explicit else [Path.cwd() / FILENAME, Path(__file__).resolve().parents[2] / FILENAME]
    )
    for path in candidates:
        if path.is_file():
            return path
    raise BadInputError(candidates[0], "pipelines file not found (pass --pipelines FILE)", "no-pipelines")


def load_pipeline(name: str, path: str | Path | None = None) -> dict:
    """The settings of pipeline ``name``; unknown names list the known ones."""
    file = find_pipelines_file(path)
    try:
        pipelines = yaml.safe_load(file.read_text()) or {}
    except yaml.YAMLError as e:
        raise BadInputError(file, f"not valid YAML ({e})", "bad-pipelines") from e
    if name not in pipelines:
        raise BadInputError(
            file, f"no pipeline named {name!r}; known: {', '.join(pipelines) or 'none'}", "unknown-pipeline"
        )
    pipeline = dict(pipelines[name])
    for key in ("source", "root"):
        if key not in pipeline:
            raise BadInputError(file, f"pipeline {name!r} lacks '{key}'", "bad-pipelines")
    return pipeline
