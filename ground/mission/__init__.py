"""The mission: its configuration, reading sources, loop and summary."""
