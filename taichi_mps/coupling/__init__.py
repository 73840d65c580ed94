"""Solid-liquid interaction models (paper section 2-2)."""
