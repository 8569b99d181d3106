"""Command-line entry points of softarm (console scripts declared in pyproject.toml)."""
