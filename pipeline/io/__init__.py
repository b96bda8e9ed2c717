"""File input and output that every stage shares: mesh reading and atomic writes."""
