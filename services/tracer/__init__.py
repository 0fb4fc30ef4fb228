"""The tracer: the fleet and every estimate in Rerun (DESIGN 5)."""
