"""The aggregator: alert rules over the fleet's estimates, a journal, fleet/status (DESIGN 4)."""
