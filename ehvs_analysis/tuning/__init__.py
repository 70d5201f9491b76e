"""Multi-objective tuning of every controller family on the same objectives (placeholder)."""
