"""The application layer: CLI, pipeline, config and rerun logging."""
