"""Dataset loading, task templates and batch collation."""
