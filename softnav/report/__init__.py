"""Tracking statistics (pure) and the report's figures (the only matplotlib user)."""
