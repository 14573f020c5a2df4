"""Pipelines (a config through cached stages) and parameter studies (many configs)."""
