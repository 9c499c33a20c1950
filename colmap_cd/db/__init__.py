"""The cd_ tables in the workspace's COLMAP database: the connection, transactions, the run log,
staging, the schema and its migrations, and the upgrade of pre-3.12 databases."""
