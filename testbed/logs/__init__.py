"""MCAP logging: Foxglove well-known schemas and JSON channels; robust reading."""
