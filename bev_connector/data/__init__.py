"""Dataset loading and batch collation (the task templates live in `bev_connector.tasks`)."""
