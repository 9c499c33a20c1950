"""The cd_ schema and its migrations, as package data (colmap_cd.sql: see pyproject.toml)."""
