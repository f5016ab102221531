"""Semantic label encoding (palette colours) and label sources."""
